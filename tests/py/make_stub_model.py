"""Builds the STAND-IN detector models used by the vision tests (not a trained model).

The real Rotation-SqueezeDet comes from `training/`; until then, and in CI, the Rust pipeline is
tested against small random-weight networks with exactly the I/O contract of docs/CONTRACTS.md:
input `image` float32 1x3x240x424, output `preds` float32 1x486x14x26 (81 anchors x 6 fields).
The graph is a stride-16 conv stack with few channels (far below 1 MB), so its outputs depend on
the image and the tract/onnxruntime cross-check means something. The biases push most confidence
logits below zero so that only a handful of anchors score high, as in a trained detector.

Also writes `stub_wrong_output.onnx` (output 1x480x14x26) and `stub_wrong_input.onnx` (declared
input 1x3x320x320) for the shape-mismatch tests, the anchors.json fixture, and in `fine/` a stand-in
with the optional fine level: a second output `preds_fine` 1x216x29x52 (4 sizes x 9 angles x 6 fields
on the stride-8 grid) and an anchors.json with the matching "fine" entry. Run with the training venv (it has `onnx`):

    training/.venv/bin/python tests/py/make_stub_model.py tests/fixtures/vision
"""

import json
import math
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

H, W = 240, 424
FH, FW = 14, 26
ANCHORS = 81
FIELDS = 6

# Sizes in pixels of the 424x240 image, w >= h (the training author publishes the real ones).
SIZES_PX = [
    [24.0, 10.0],
    [36.0, 14.0],
    [48.0, 18.0],
    [64.0, 24.0],
    [80.0, 30.0],
    [100.0, 38.0],
    [40.0, 36.0],
    [120.0, 44.0],
    [150.0, 56.0],
]
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def conv(name, x, w, b, stride, pads, out):
    return [
        helper.make_node(
            "Conv", [x, f"{name}_w", f"{name}_b"], [out], strides=stride, pads=pads, name=name
        )
    ], [numpy_helper.from_array(w, f"{name}_w"), numpy_helper.from_array(b, f"{name}_b")]


FINE_HW = (29, 52)
FINE_SIZES_PX = [[12.0, 5.0], [18.0, 7.0], [24.0, 9.0], [30.0, 12.0]]


def build(out_channels: int, seed: int, in_hw=(H, W), out_hw=(FH, FW), fine: bool = False) -> onnx.ModelProto:
    rng = np.random.default_rng(seed)
    nodes, inits = [], []

    def add(name, x, cin, cout, k, stride, relu, out, scale=None, bias=None):
        fan_in = cin * k[0] * k[1]
        s = scale if scale is not None else math.sqrt(2.0 / fan_in)
        w = rng.standard_normal((cout, cin, k[0], k[1])) * s
        if name.startswith("head"):
            # Confidence rows get larger weights so some anchors do cross a 0.5 threshold.
            w[FIELDS - 1 :: FIELDS] *= 4.0
        w = w.astype(np.float32)
        b = bias if bias is not None else np.zeros(cout, np.float32)
        n, i = conv(name, x, w, b.astype(np.float32), stride, [0, 0, 0, 0], out + ("_pre" if relu else ""))
        nodes.extend(n)
        inits.extend(i)
        if relu:
            nodes.append(helper.make_node("Relu", [out + "_pre"], [out], name=name + "_relu"))

    # 240x424 -> 60x106 -> 15x26 -> 14x26 (a 2x1 kernel trims one row, as ceil pools do in v1.1).
    add("c1", "image", 3, 8, (4, 4), [4, 4], True, "f1")
    add("c2", "f1", 8, 16, (4, 4), [4, 4], True, "f2")
    add("c3", "f2", 16, 16, (2, 1), [1, 1], True, "f3")
    bias = np.zeros(out_channels, np.float32)
    # Per field: small deltas, and confidence logits mostly negative.
    for c in range(out_channels):
        f = c % FIELDS
        bias[c] = -2.5 if f == 5 else 0.0
    add("head", "f3", 16, out_channels, (1, 1), [1, 1], False, "preds", scale=0.12, bias=bias)
    outputs = [helper.make_tensor_value_info("preds", TensorProto.FLOAT, [1, out_channels, *out_hw])]
    if fine:
        # 60x106 -> 30x53 -> 29x52 (a 2x2 kernel trims a row and a column).
        n_fine = len(FINE_SIZES_PX) * 9 * FIELDS
        add("c2f", "f1", 8, 16, (2, 2), [2, 2], True, "f2f")
        fbias = np.array([-2.5 if c % FIELDS == 5 else 0.0 for c in range(n_fine)], np.float32)
        add("head_fine", "f2f", 16, n_fine, (2, 2), [1, 1], False, "preds_fine", scale=0.12, bias=fbias)
        outputs.append(helper.make_tensor_value_info("preds_fine", TensorProto.FLOAT, [1, n_fine, *FINE_HW]))

    graph = helper.make_graph(
        nodes,
        "rotation_squeezedet_stand_in",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, *in_hw])],
        outputs,
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    model.doc_string = "STAND-IN for tests: random weights, the real model's I/O contract only"
    onnx.checker.check_model(model)
    return model


def main() -> None:
    out_dir = Path(sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/vision")
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx.save(build(ANCHORS * FIELDS, seed=7), out_dir / "stub_detector.onnx")
    onnx.save(build(480, seed=8), out_dir / "stub_wrong_output.onnx")
    # Declares a 320x320 input (as a square-trained export would): refused before any inference.
    onnx.save(build(ANCHORS * FIELDS, seed=9, in_hw=(320, 320), out_hw=(19, 20)), out_dir / "stub_wrong_input.onnx")
    anchors = {
        "sizes_px": SIZES_PX,
        "angles_rad": [a * math.pi / 9 for a in range(9)],
        "input": [H, W],
        "grid": [FH, FW],
        "mean": MEAN,
        "std": STD,
    }
    (out_dir / "anchors.json").write_text(json.dumps(anchors, indent=2) + "\n")
    (out_dir / "fine").mkdir(exist_ok=True)
    onnx.save(build(ANCHORS * FIELDS, seed=11, fine=True), out_dir / "fine" / "stub_detector.onnx")
    anchors["fine"] = {"sizes_px": FINE_SIZES_PX, "grid": list(FINE_HW)}
    (out_dir / "fine" / "anchors.json").write_text(json.dumps(anchors, indent=2) + "\n")


if __name__ == "__main__":
    main()
