"""Cross-check of the Rust detector (tract) against onnxruntime + a Python reference decode.

The `aerograsp` binary ($AEROGRASP_BIN, else target/{release,debug}/aerograsp under the repository
or $CARGO_TARGET_DIR) runs `detect --json` on generated 424x240 scenes; the same images go through
onnxruntime and (a) `tests/py/ref_decode.py` (the vision author's, numpy + shapely) and (b) the
training author's `training/aerograsp_train/decode.py` when it is present. Boxes must agree within
0.5 px and 0.5 degrees, scores within 1e-3. Models: the committed STAND-IN
(tests/fixtures/vision/stub_detector.onnx, random weights, the real I/O contract), plus the real
`models/rotation_squeezedet.onnx` (or $AEROGRASP_MODEL) when it exists.

Images of another size with the model's aspect ratio (636x360, 848x480) go through the same
pixel-centre bilinear resize on both sides (ref_decode.resize_bilinear mirrors the Rust one; PIL's
resize antialiases, so it is not used), and boxes are compared in the original image's pixels.
Run: .venv/bin/python -m pytest tests/py/test_vision_crosscheck.py
"""

from __future__ import annotations

import importlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "tests" / "fixtures" / "vision"
sys.path.insert(0, str(Path(__file__).resolve().parent))
import ref_decode  # noqa: E402

ort = pytest.importorskip("onnxruntime")
Image = pytest.importorskip("PIL.Image")
ImageDraw = pytest.importorskip("PIL.ImageDraw")


def find_binary() -> Path | None:
    env = os.environ.get("AEROGRASP_BIN")
    if env:
        return Path(env)
    roots = [REPO / "target"]
    if os.environ.get("CARGO_TARGET_DIR"):
        roots.insert(0, Path(os.environ["CARGO_TARGET_DIR"]))
    for root in roots:
        for profile in ("release", "debug"):
            p = root / profile / "aerograsp"
            if p.is_file():
                return p
    return None


@pytest.fixture(scope="module")
def binary() -> Path:
    b = find_binary()
    if b is None:
        pytest.skip("no aerograsp binary: build it (cargo build) or set AEROGRASP_BIN")
    r = subprocess.run([str(b), "detect", "--help"], capture_output=True, timeout=30)
    if r.returncode != 0:
        pytest.skip(f"{b} has no `detect` subcommand yet")
    return b


def training_decode():
    """training/aerograsp_train/decode.py, imported without the rest of the training package."""
    candidates = [REPO / "training"]
    if os.environ.get("AEROGRASP_TRAINING_DIR"):
        candidates.insert(0, Path(os.environ["AEROGRASP_TRAINING_DIR"]))
    for root in candidates:
        if (root / "aerograsp_train" / "decode.py").is_file():
            sys.path.insert(0, str(root))
            try:
                return importlib.import_module("aerograsp_train.decode")
            except Exception as exc:  # a broken or torch-importing module must not hide our check
                pytest.fail(f"{root}/aerograsp_train/decode.py does not import in the test venv: {exc}")
            finally:
                sys.path.remove(str(root))
    return None


def calibrated_stand_in() -> Path:
    """The fine stand-in with made-up score calibrations (every feature, weights chosen to reorder the
    boxes; the IoU* block differs from the exact one, so using the wrong one shows), written to a temporary
    directory once per run."""
    global _CALIBRATED
    if _CALIBRATED is None:
        d = Path(tempfile.mkdtemp(prefix="aerograsp-calibrated-"))
        shutil.copy(FIXTURES / "fine" / "stub_detector.onnx", d / "stub_detector.onnx")
        anchors = json.loads((FIXTURES / "fine" / "anchors.json").read_text())
        anchors["score_calibration"] = dict(
            candidate_min_score=0.3, bias=-1.5, fitted_on="made up for the cross-check",
            features=["logit", "log_long_px", "log_short_px", "log_long_px_sq", "log_voters", "log_voter_score_sum"],
            weights=[0.8, 1.2, -0.7, -0.1, 1.5, -0.4])
        anchors["score_calibration_approx"] = dict(
            anchors["score_calibration"], bias=-0.5, weights=[0.5, 1.0, -0.2, -0.1, 0.7, 0.6])
        (d / "anchors.json").write_text(json.dumps(anchors))
        _CALIBRATED = d / "stub_detector.onnx"
    return _CALIBRATED


_CALIBRATED = None


def models() -> list[tuple[str, Path, float]]:
    out = [("stand-in", FIXTURES / "stub_detector.onnx", 0.5),
           ("stand-in-fine", FIXTURES / "fine" / "stub_detector.onnx", 0.5),  # with preds_fine
           ("stand-in-calibrated", calibrated_stand_in(), 0.4)]  # with a score calibration
    real = Path(os.environ.get("AEROGRASP_MODEL", REPO / "models" / "rotation_squeezedet.onnx"))
    if real.is_file() and (real.parent / "anchors.json").is_file():
        # Early checkpoints score everything low: threshold 0 keeps the top-N, so boxes are compared.
        out.append(("real", real, 0.0))
    return out


def scene(path: Path, seed: int, w: int = 424, h: int = 240) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.integers(40, 140, 3)
    noise = rng.normal(0, 12, (h, w, 3))
    img = Image.fromarray(np.clip(base + noise, 0, 255).astype(np.uint8))
    d = ImageDraw.Draw(img)
    for _ in range(int(rng.integers(2, 6))):
        cx, cy = rng.uniform(20, w - 20), rng.uniform(20, h - 20)
        L, S, t = rng.uniform(15, 90), rng.uniform(5, 25), rng.uniform(0, math.pi)
        pts = ref_decode.corners([cx, cy, L, S, t])
        d.polygon(pts, fill=tuple(int(v) for v in rng.integers(0, 255, 3)))
    img.save(path)
    return np.asarray(Image.open(path).convert("RGB"))


def run_detect(binary: Path, model: Path, images: list[Path], threshold: float, iou: str, voting: bool = True) -> dict:
    r = subprocess.run(
        [str(binary), "detect", "--json", "--model", str(model), "--threshold", str(threshold), "--iou", iou,
         *([] if voting else ["--no-vote"]), *map(str, images)],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def scale_boxes(ref, sx: float, sy: float):
    s = (sx + sy) / 2
    return [([b[0] * sx, b[1] * sy, b[2] * s, b[3] * s, b[4]], score) for b, score in ref]


def assert_same(rust: list[dict], ref: list[tuple[list[float], float]], what: str) -> None:
    assert len(rust) == len(ref), f"{what}: rust {len(rust)} boxes, reference {len(ref)}"
    unmatched = list(range(len(ref)))
    for rb in rust:
        best = min(unmatched, key=lambda n: math.hypot(ref[n][0][0] - rb["cx"], ref[n][0][1] - rb["cy"]))
        unmatched.remove(best)
        box, score = ref[best]
        box = ref_decode.normalize(box)
        assert abs(rb["cx"] - box[0]) < 0.5 and abs(rb["cy"] - box[1]) < 0.5, f"{what}: {rb} vs {box}"
        assert abs(rb["w"] - box[2]) < 0.5 and abs(rb["h"] - box[3]) < 0.5, f"{what}: {rb} vs {box}"
        period = math.pi / 2 if abs(box[2] - box[3]) < 1e-3 * box[2] else math.pi
        d = abs(rb["theta_rad"] - box[4]) % period
        assert min(d, period - d) < math.radians(0.5), f"{what}: theta {rb['theta_rad']} vs {box[4]}"
        assert abs(rb["score"] - score) < 1e-3, f"{what}: score {rb['score']} vs {score}"


@pytest.mark.parametrize("iou,voting", [("exact", True), ("approx", True), ("exact", False)],
                         ids=["exact", "approx", "exact-no-vote"])
@pytest.mark.parametrize("name,model,threshold", models(), ids=[m[0] for m in models()])
def test_rust_pipeline_matches_onnxruntime_and_reference(binary, tmp_path, name, model, threshold, iou, voting):
    anchors = json.loads((model.parent / "anchors.json").read_text())
    paths, arrays = [], []
    for seed in range(4):
        p = tmp_path / f"scene{seed}.png"
        arrays.append(scene(p, seed))
        paths.append(p)
    report = run_detect(binary, model, paths, threshold, iou, voting)
    sess = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    train = training_decode()
    total = 0
    for p, rgb, res in zip(paths, arrays, report["images"]):
        assert res["error"] is None and not res["resized"]
        outs = sess.run(None, {sess.get_inputs()[0].name: ref_decode.preprocess(rgb, anchors)})
        fine = outs[1] if len(outs) > 1 else None
        ref = ref_decode.decode(outs[0], anchors, threshold=threshold, iou=iou, voting=voting, preds_fine=fine)
        assert_same(res["detections"], [(b, s) for b, s, _ in ref], f"{name}/{p.name} vs ref_decode")
        assert [d["anchor"] for d in res["detections"]] == [a for _, _, a in ref]
        if train is not None:
            boxes, scores = train.detect(outs if fine is not None else outs[0], anchors, min_score=threshold, top_n=64,
                                         nms_iou=0.4, vote=voting, iou=iou)
            assert_same(res["detections"], list(zip(boxes.tolist(), scores.tolist())),
                        f"{name}/{p.name} vs training decode.py")
        total += len(res["detections"])
    assert total > 0, f"{name}: no boxes on these scenes, so nothing was compared"
    if "score_calibration" in anchors:
        def ref_scores(table: dict) -> list[list[float]]:
            """ref_decode's scores of every scene with another anchors table (other calibration blocks)."""
            out = []
            for rgb in arrays:
                outs = sess.run(None, {sess.get_inputs()[0].name: ref_decode.preprocess(rgb, table)})
                ref = ref_decode.decode(outs[0], table, threshold=threshold, iou=iou, voting=voting,
                                        preds_fine=outs[1] if len(outs) > 1 else None)
                out.append([round(s, 6) for _, s, _ in ref])
            return out

        rescored = [[round(d["score"], 6) for d in r["detections"]] for r in report["images"]]
        raw = {k: v for k, v in anchors.items() if k not in ("score_calibration", "score_calibration_approx")}
        assert rescored != ref_scores(raw), f"{name}: the calibration changed no score, so it was not compared"
        if iou == "approx" and "score_calibration_approx" in anchors:
            # the IoU* block was the one applied: the exact block alone gives other scores
            exact_only = {k: v for k, v in anchors.items() if k != "score_calibration_approx"}
            assert rescored != ref_scores(exact_only), f"{name}: the IoU* calibration gave the exact one's scores"
    if "fine" in anchors:
        n_coarse = 81 * anchors["grid"][0] * anchors["grid"][1]
        assert any(d["anchor"] >= n_coarse for r in report["images"] for d in r["detections"]), \
            f"{name}: no box came from the fine level, so its decode was not compared"


def test_resized_images_match_the_reference_resize(binary, tmp_path):
    model = FIXTURES / "stub_detector.onnx"
    anchors = json.loads((FIXTURES / "anchors.json").read_text())
    sess = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    paths, arrays = [], []
    for seed, (w, h) in enumerate([(636, 360), (848, 480)]):
        p = tmp_path / f"big{seed}.png"
        arrays.append(scene(p, 10 + seed, w, h))
        paths.append(p)
    report = run_detect(binary, model, paths, 0.5, "exact")
    total = 0
    for rgb, res in zip(arrays, report["images"]):
        assert res["error"] is None and res["resized"]
        h, w = rgb.shape[:2]
        preds = sess.run(None, {sess.get_inputs()[0].name: ref_decode.preprocess(rgb, anchors)})[0]
        ref = [(b, s) for b, s, _ in ref_decode.decode(preds, anchors, threshold=0.5)]
        assert_same(res["detections"], scale_boxes(ref, w / 424, h / 240), f"{w}x{h}")
        total += len(ref)
    assert total > 0


def test_cli_errors_name_the_file(binary, tmp_path):
    missing = tmp_path / "none.onnx"
    img = tmp_path / "a.png"
    scene(img, 1)
    r = subprocess.run([str(binary), "detect", "--model", str(missing), str(img)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and str(missing) in r.stderr, r.stderr
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"nope")
    r = subprocess.run([str(binary), "detect", "--model", str(FIXTURES / "stub_detector.onnx"), str(img), str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "bad.png" in r.stderr, r.stderr
    assert "a.png: 424x240" in r.stdout


def test_bench_reports_stages_and_the_onnxruntime_peer(binary):
    env = dict(os.environ, AEROGRASP_PYTHON=sys.executable)
    r = subprocess.run([str(binary), "bench", "detect", "--json", "--model", str(FIXTURES / "stub_detector.onnx"),
                        "--iterations", "3", "--warmup", "1"], capture_output=True, text=True, timeout=300, env=env,
                       cwd=REPO)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert [run["threads"] for run in rep["runs"]] == [1, 2]
    # keyed by thread count, the ratio from the same run, and which count the daemon runs
    assert set(rep["total_median_ms_by_threads"]) == {"1", "2"} and min(rep["total_median_ms_by_threads"].values()) > 0
    assert set(rep["tract_over_ort_by_threads"]) == {"1", "2"}
    assert rep["daemon_threads"] >= 1
    assert rep["total_median_ms_at_daemon_threads"] == rep["total_median_ms_by_threads"][str(rep["daemon_threads"])]
    for run in rep["runs"]:
        assert run["peer"] is not None, run["peer_error"]
        assert run["peer"]["engine"] == "onnxruntime" and run["tract_over_ort"] > 0
        for k in ("preprocess", "inference", "decode_nms", "total"):
            assert run[k]["p99_ms"] >= run[k]["median_ms"] > 0
