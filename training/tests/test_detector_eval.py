"""evaluate.py --detector: the Rust binary's JSON read back per image, its failures named."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import evaluate as E  # noqa: E402

BINARY = os.path.join(ROOT, "target", "release", "aerograsp")
MODEL = os.path.join(ROOT, "models", "rotation_squeezedet.onnx")


def doc(*images):
    return {"model": "m.onnx", "iou": "exact", "threshold": 0.05, "images": list(images)}


def image(path, dets=(), error=None):
    return {"image": path, "width": 424, "height": 240, "resized": False, "error": error,
            "detections": [dict(cx=c[0], cy=c[1], w=c[2], h=c[3], theta_rad=c[4], theta_deg=0.0, score=c[5], anchor=0)
                           for c in dets]}


def test_boxes_and_scores_per_image_in_the_decoder_layout():
    out = E.detector_boxes(doc(image("a.png", [(10, 20, 30, 8, 1.5, 0.9), (5, 6, 7, 3, 0.1, 0.2)]), image("b.png")),
                           ["a.png", "b.png"])
    boxes, scores = out["a.png"]
    assert boxes.shape == (2, 5) and boxes[0].tolist() == [10, 20, 30, 8, 1.5]
    assert scores.tolist() == [0.9, 0.2]
    assert out["b.png"][0].shape == (0, 5) and out["b.png"][1].shape == (0,)


def test_an_image_the_binary_failed_on_is_named():
    with pytest.raises(ValueError, match="b.png: unreadable"):
        E.detector_boxes(doc(image("a.png"), image("b.png", error="unreadable")), ["a.png", "b.png"])


def test_an_image_left_out_is_named():
    with pytest.raises(ValueError, match=r"c.png: not in the detector's output \(1 image"):
        E.detector_boxes(doc(image("a.png")), ["a.png", "c.png"])


def test_a_failing_binary_is_reported_with_its_exit_status(tmp_path):
    fake = tmp_path / "fake"
    fake.write_text("#!/bin/sh\necho 'no model here' >&2\nexit 3\n")
    fake.chmod(0o755)
    with pytest.raises(ValueError, match="exited 3 on x.png.*no model here"):
        E.run_detector(str(fake), ["x.png"], "m.onnx", "a.json", 0.05, "exact")


@pytest.mark.skipif(not (os.path.exists(BINARY) and os.path.exists(MODEL)), reason="needs target/release/aerograsp")
def test_an_unreadable_image_is_named_from_the_report(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="bad.png: ") as e:
        E.run_detector(BINARY, [str(bad)], MODEL, os.path.join(ROOT, "models", "anchors.json"), 0.05, "exact")
    assert "exited" not in str(e.value)  # the report's own error for the image, not the exit status


@pytest.mark.skipif(not (os.path.exists(BINARY) and os.path.exists(MODEL)), reason="needs target/release/aerograsp")
def test_the_real_binary_output_reads_back(tmp_path):
    from PIL import Image

    paths = []
    rng = np.random.default_rng(3)
    for i in range(2):
        p = str(tmp_path / f"frame{i}.png")
        Image.fromarray(rng.integers(0, 255, (240, 424, 3), dtype=np.uint8)).save(p)
        paths.append(p)
    anchors = os.path.join(ROOT, "models", "anchors.json")
    out = E.run_detector(BINARY, paths, MODEL, anchors, 0.0, "approx")
    assert set(out) == set(paths)
    for boxes, scores in out.values():
        assert boxes.shape[1] == 5 and len(boxes) == len(scores) and len(boxes) > 0  # threshold 0 keeps boxes
        assert np.all((scores >= 0) & (scores <= 1))
    # the same call as one JSON document, to see the schema is the one detector_boxes read
    r = subprocess.run([BINARY, "detect", "--json", "--threshold", "0", "--model", MODEL, paths[0]],
                       capture_output=True, text=True, check=True)
    assert json.loads(r.stdout)["images"][0]["image"] == paths[0]
