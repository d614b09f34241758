"""compare.py: the paired bootstrap of two models on the same images, and the records evaluate.py saves for it."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import compare as C  # noqa: E402
import evaluate as E  # noqa: E402
from test_bootstrap import _split  # noqa: E402


def _model(n_img, rng, p_find=0.7):
    """test_bootstrap's made-up evaluation as a records set, with image names."""
    det_image, scores, tps, gts, theta_image, theta = _split(n_img, rng, p_find)
    return dict(images=np.array([f"shard_00000/img_{i:04d}.jpg" for i in range(n_img)]),
                det_image=np.array(det_image), det_score=np.array(scores), det_tp=np.array(tps),
                gts_per_image=np.array(gts, dtype=np.int64), theta_image=np.array(theta_image),
                theta_deg=np.array(theta))


def _save(path, r):
    E.save_records(str(path), list(r["images"]), r["det_image"], r["det_score"], r["det_tp"], r["gts_per_image"],
                   r["theta_image"], r["theta_deg"])
    return str(path)


def test_a_model_against_itself_differs_by_nothing_in_every_draw():
    r = _model(150, np.random.default_rng(0))
    out = C.paired_bootstrap(r, r, resamples=200)
    for k in ("ap50_all_point", "theta_err_deg_median", "theta_err_deg_p95"):
        d = out["b_minus_a"][k]
        assert d["value"] == 0 and d["lo"] == 0 and d["hi"] == 0 and d["se"] == 0, k
    assert out["b_minus_a"]["ap50_all_point"]["share_b_higher"] == 0
    assert out["a"] == out["b"]


def test_a_model_that_finds_more_bottles_is_higher_in_nearly_every_draw():
    rng = np.random.default_rng(1)
    a = _model(300, rng)
    # b: a, plus a confident TP on 20 images where a found nothing
    missed = [i for i in range(300) if i not in set(a["det_image"][a["det_tp"]])][:20]
    b = dict(a, det_image=np.concatenate([a["det_image"], missed]),
             det_score=np.concatenate([a["det_score"], np.full(len(missed), 0.95)]),
             det_tp=np.concatenate([a["det_tp"], np.ones(len(missed), dtype=bool)]))
    out = C.paired_bootstrap(a, b, resamples=300)
    d = out["b_minus_a"]["ap50_all_point"]
    assert d["value"] > 0 and d["lo"] > 0 and d["share_b_higher"] > 0.99
    # the point figures are the plain AP of each model
    assert out["a"]["ap50_all_point"] == round(E.voc_ap(a["det_score"], a["det_tp"], 300), 4)
    assert out["b"]["ap50_all_point"] == round(E.voc_ap(b["det_score"], b["det_tp"], 300), 4)


def test_pairing_is_much_steadier_than_two_separate_intervals():
    rng = np.random.default_rng(2)
    a = _model(400, rng)
    # b: a with its scores jittered a little, so both models find the same bottles
    b = dict(a, det_score=np.clip(a["det_score"] + rng.normal(0, 0.02, len(a["det_score"])), 0, 1))
    out = C.paired_bootstrap(a, b, resamples=400, seed=1)
    se_a = E.bootstrap(a["det_image"], a["det_score"], a["det_tp"], a["gts_per_image"], a["theta_image"],
                       a["theta_deg"], resamples=400, seed=1)["ap50_all_point"]["se"]
    assert out["b_minus_a"]["ap50_all_point"]["se"] < 0.3 * se_a * 2 ** 0.5
    assert C.paired_bootstrap(a, b, resamples=400, seed=1) == out  # seeded


def test_records_round_trip_and_the_cli(tmp_path, capsys):
    rng = np.random.default_rng(3)
    pa, pb = _save(tmp_path / "a.npz", _model(60, rng)), _save(tmp_path / "b.npz", _model(60, rng, p_find=0.9))
    r = C.load_records(pa)
    assert r["images"][5] == "shard_00000/img_0005.jpg" and r["det_tp"].dtype == bool
    assert C.main([pa, pb, "--resamples", "50", "--out", str(tmp_path / "c.json")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.load(open(tmp_path / "c.json"))
    assert printed["a"]["records"] == pa and printed["images"] == 60 and printed["resamples"] == 50
    assert C.main([pa, pb, "--out", str(tmp_path / "no" / "c.json")]) == 2
    assert "no such directory" in capsys.readouterr().err


def test_bad_records_are_named(tmp_path, capsys):
    rng = np.random.default_rng(4)
    good = _model(30, rng)
    pa = _save(tmp_path / "a.npz", good)
    np.savez(tmp_path / "nokey.npz", images=good["images"])
    with pytest.raises(C.RecordsError, match=r"nokey.npz: not an evaluate.py --records file \(no det_image"):
        C.load_records(str(tmp_path / "nokey.npz"))
    bad = dict(good, det_image=np.where(np.arange(len(good["det_image"])) == 2, 30, good["det_image"]))
    with pytest.raises(C.RecordsError, match=r"det_image\[2\] = 30 is not an image index \(0..29\)"):
        C.load_records(_save(tmp_path / "bad.npz", bad))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(C.RecordsError, match="junk.npz: cannot read records"):
        C.load_records(str(tmp_path / "junk.npz"))
    with pytest.raises(C.RecordsError, match="missing.npz: cannot read records"):
        C.load_records(str(tmp_path / "missing.npz"))
    other = dict(good, images=np.array([f"shard_00001/img_{i:04d}.jpg" for i in range(30)]))
    po = _save(tmp_path / "other.npz", other)
    assert C.main([pa, po]) == 1
    assert "image 0 is shard_00000/img_0000.jpg in" in capsys.readouterr().err
    fewer = {k: v[:20] if k in ("images", "gts_per_image") else v for k, v in good.items()}
    fewer = dict(fewer, det_image=good["det_image"][good["det_image"] < 20],
                 det_score=good["det_score"][good["det_image"] < 20], det_tp=good["det_tp"][good["det_image"] < 20],
                 theta_image=good["theta_image"][good["theta_image"] < 20],
                 theta_deg=good["theta_deg"][good["theta_image"] < 20])
    assert C.main([pa, _save(tmp_path / "fewer.npz", fewer)]) == 1
    assert "has 30 images" in capsys.readouterr().err and C.main([pa, pa, "--resamples", "0"]) == 2


MODEL = os.path.join(ROOT, "models", "rotation_squeezedet.onnx")


@pytest.mark.skipif(not os.path.exists(MODEL), reason="needs the committed model")
def test_evaluate_saves_the_records_of_what_it_scored(tmp_path, capsys):
    """A real evaluation of the committed model on a few freshly rendered images: the records reproduce its
    AP and theta figures, and two decodes of the same images compare."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("mujoco")
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    subprocess.run([sys.executable, os.path.join(HERE, "gen_data.py"), "--split", "val", "--first", "99",
                    "--shards", "1", "--per-shard", "8", "--out", str(tmp_path / "data")], check=True, env=env,
                   capture_output=True)
    data = str(tmp_path / "data" / "val")
    outs = []
    for name, extra in (("vote", []), ("novote", ["--no-vote"])):
        rec, js = str(tmp_path / f"{name}.npz"), str(tmp_path / f"{name}.json")
        assert E.main(["--data", data, "--max-images", "8", "--bootstrap", "0", "--records", rec, "--out", js]
                      + extra) == 0
        outs.append((C.load_records(rec), json.load(open(js))))
    capsys.readouterr()
    r, doc = outs[0]
    assert list(r["images"]) == [f"shard_00099/img_{i:04d}.jpg" for i in range(8)]
    assert int(r["gts_per_image"].sum()) == doc["test_boxes"]
    assert len(r["theta_deg"]) == doc["theta_err_n"]
    out = C.paired_bootstrap(r, outs[1][0], resamples=20)
    assert out["a"]["ap50_all_point"] == doc["ap50_all_point"]
    assert out["b"]["ap50_all_point"] == outs[1][1]["ap50_all_point"]
    if doc["theta_err_n"]:
        assert abs(out["a"]["theta_err_deg_p95"] - doc["theta_err_deg_p95"]) < 0.006


def test_evaluate_refuses_a_records_path_it_could_not_write_before_evaluating(tmp_path, capsys):
    assert E.main(["--records", str(tmp_path / "r.json")]) == 2
    assert "must end in .npz" in capsys.readouterr().err
    assert E.main(["--records", str(tmp_path / "no" / "r.npz")]) == 2
    assert "no such directory" in capsys.readouterr().err
    assert E.main(["--out", str(tmp_path / "no" / "e.json")]) == 2
    assert "--out" in capsys.readouterr().err
