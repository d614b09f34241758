"""Export a checkpoint (or a random init) to models/rotation_squeezedet.onnx + models/anchors.json.

The ONNX file follows docs/CONTRACTS.md "Detector model" exactly: input `image` 1x3x240x424,
output `preds` 1x486x14x26, opset 13; a p8-head model adds the output `preds_fine` 1x216x29x52 and
anchors.json its "fine" level. After export it is run in onnxruntime and compared with the
torch model, and its contract decode (aerograsp_train.decode) is checked against the training-time
decode with the network's own anchor centres.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _constant_pads(path: str, out_shapes, top_down_pad=(0, 0)) -> None:
    """Replace the exporter's computed Pad amounts by constants and drop the dead subgraph.

    The legacy exporter builds each ZeroPad2d's `pads` input from ConstantOfShape/Slice/Transpose;
    a plain initializer is the same value and leaves nothing for tract to fold. A Pad before a
    MaxPool is a pool's right/bottom pad (1, 1); the only other one is p8td's top-down path, padded
    by `top_down_pad` (rows, cols) at the bottom/right.
    """
    import numpy as np
    import onnx
    from onnx import numpy_helper

    m = onnx.load(path)
    g = m.graph
    consumers = {}
    for n in g.node:
        for x in n.input:
            consumers.setdefault(x, []).append(n.op_type)
    for i, n in enumerate([n for n in g.node if n.op_type == "Pad"]):
        name = f"pads_right_bottom_{i}"
        rows, cols = (1, 1) if consumers.get(n.output[0]) == ["MaxPool"] else top_down_pad
        g.initializer.append(numpy_helper.from_array(np.array([0, 0, 0, 0, 0, 0, rows, cols], dtype=np.int64), name))
        del n.input[1:]
        n.input.append(name)
    while True:
        used = {x for n in g.node for x in n.input} | {o.name for o in g.output}
        dead = [n for n in g.node if not any(o in used for o in n.output)]
        if not dead:
            break
        for n in dead:
            g.node.remove(n)
    for o, shape in zip(g.output, out_shapes):
        for d, v in zip(o.type.tensor_type.shape.dim, shape):
            d.ClearField("dim_param")
            d.dim_value = int(v)
    onnx.checker.check_model(m, full_check=True)
    onnx.save(m, path)


def _separable_pools(path: str) -> None:
    """Rewrite each ZeroPad2d + MaxPool(3x3, stride 2) pair as two MaxPools: 3x1 stride (2, 1), then 1x3
    stride (1, 2), with the right/bottom pad as the pools' own `pads`.

    The result is bit-identical (max is separable; ONNX pool padding never wins, and the zero pad never
    won either because every pooled tensor is a ReLU output). tract runs the vertical pass as contiguous
    vectorized row maxima and leaves only 3 of the 9 strided scalar taps per output: measured with
    `aerograsp bench detect --threads 1`, 28.5 -> 25.4 ms median inference (perf: max-pool 16 % -> 8.6 %).
    """
    import onnx
    from onnx import helper

    m = onnx.load(path)
    g = m.graph
    producer = {o: n for n in g.node for o in n.output}
    nodes, pads_used = [], set()
    for n in g.node:
        pad = producer.get(n.input[0]) if n.op_type == "MaxPool" else None
        if pad is None or pad.op_type != "Pad":
            nodes.append(n)
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        assert list(attrs.get("kernel_shape")) == [3, 3] and list(attrs.get("strides")) == [2, 2], attrs
        assert not any(attrs.get("pads", [0, 0, 0, 0])) and not attrs.get("ceil_mode", 0), attrs
        pads_used.add(id(pad))
        mid = n.output[0] + "_rows"
        nodes.append(helper.make_node("MaxPool", [pad.input[0]], [mid], name=n.name + "_rows",
                                      kernel_shape=[3, 1], strides=[2, 1], pads=[0, 0, 1, 0]))
        nodes.append(helper.make_node("MaxPool", [mid], list(n.output), name=n.name + "_cols",
                                      kernel_shape=[1, 3], strides=[1, 2], pads=[0, 0, 0, 1]))
    nodes = [n for n in nodes if id(n) not in pads_used]
    del g.node[:]
    g.node.extend(nodes)
    used = {x for n in g.node for x in n.input}
    for init in [i for i in g.initializer if i.name not in used]:
        g.initializer.remove(init)
    onnx.checker.check_model(m, full_check=True)
    onnx.save(m, path)


def main(argv=None) -> int:
    import numpy as np
    import torch

    from aerograsp_train import anchors as A
    from aerograsp_train import decode as D
    from aerograsp_train.model import FINE_LEVEL_HEADS, ExportWrapper, RotationSqueezeDet, fuse

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ckpt", help="checkpoint .pt (default: random init, needs --anchors)")
    ap.add_argument("--anchors", help="anchors json with sizes_px (used with a random init)")
    ap.add_argument("--out-dir", default=os.path.join(ROOT, "models"))
    ap.add_argument("--opset", type=int, default=13)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    info = {}
    ck = torch.load(args.ckpt, map_location="cpu", weights_only=False) if args.ckpt else None
    model = RotationSqueezeDet(head=ck.get("head", "linear") if ck else "linear", ranks=ck.get("ranks") if ck else None)
    if ck is not None:
        model.load_state_dict(ck["model"])
        sizes = ck["sizes_px"]
        info = dict(step=ck["step"], run=ck.get("run"), head=ck.get("head", "linear"), **({"ranks": ck["ranks"]} if ck.get("ranks") else {}))
    else:
        if not args.anchors:
            ap.error("a random init needs --anchors")
        sizes = A.load(args.anchors)["sizes_px"]
        torch.manual_seed(0)
    model.eval()
    H, W = A.IMAGE_HW
    fh, fw = A.grid_size(H, W)
    fine = model.head_kind in FINE_LEVEL_HEADS
    levels = A.levels(sizes, (H, W), fine)  # (sizes, Fh, Fw, stride, offset_px) per output
    offsets = [A.export_offsets(*lv) for lv in levels]
    # p8td's upsampled coarse grid (2*Fh x 2*Fw) is padded to the fine one
    top_down_pad = (levels[1][1] - 2 * fh, levels[1][2] - 2 * fw) if fine else (0, 0)
    wrapper = ExportWrapper(fuse(model), *offsets).eval()
    os.makedirs(args.out_dir, exist_ok=True)
    onnx_path = os.path.join(args.out_dir, "rotation_squeezedet.onnx")
    x = torch.randn(1, 3, H, W)
    outputs = ["preds", "preds_fine"] if fine else ["preds"]
    torch.onnx.export(wrapper, x, onnx_path, opset_version=args.opset, input_names=["image"],
                      output_names=outputs, dynamo=False)
    _constant_pads(onnx_path, [(1, len(off), gh, gw) for off, (_, gh, gw, _, _) in zip(offsets, levels)],
                   top_down_pad=top_down_pad)
    _separable_pools(onnx_path)
    aj = A.anchors_json(sizes, fh, fw, fine=fine)
    with open(os.path.join(args.out_dir, "anchors.json"), "w") as f:
        json.dump(aj, f, indent=1)

    # checks: onnxruntime == torch, contract decode == training decode
    import onnxruntime as ort

    sess = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    outs = sess.run(outputs, {"image": x.numpy()})
    with torch.no_grad():
        raws, refs = model(x), wrapper(x)
    raws = [r.numpy() for r in (raws if fine else (raws,))]
    refs = [r.numpy() for r in (refs if fine else (refs,))]
    b_contract, _ = D.decode_all(outs if fine else outs[0], aj)
    err_ort = err_fuse = err_dec = 0.0
    row = 0
    for out, raw, ref, off, (sz, gh, gw, stride, off_px) in zip(outs, raws, refs, offsets, levels):
        k = len(sz) * A.N_ANGLES
        assert out.shape == (1, k * 6, gh, gw), out.shape
        err_ort = max(err_ort, float(np.abs(out - ref).max()))
        err_fuse = max(err_fuse, float(np.abs(ref - (raw + off[None])).max()))
        ta = A.train_anchors(sz, gh, gw, stride, off_px)
        p = raw[0].reshape(k, 6, gh, gw)
        cx = (ta[..., 0] + p[:, 0] * ta[..., 2]).reshape(-1)
        cy = (ta[..., 1] + p[:, 1] * ta[..., 3]).reshape(-1)
        n = len(cx)
        err_dec = max(err_dec, float(np.abs(b_contract[row:row + n, 0] - cx).max()),
                      float(np.abs(b_contract[row:row + n, 1] - cy).max()))
        row += n
    out = outs[0]
    size_mb = os.path.getsize(onnx_path) / 1e6
    print(json.dumps(dict(onnx=onnx_path, size_mb=round(size_mb, 2), output_shape=list(out.shape), grid=[fh, fw],
                          **(dict(fine_shape=list(outs[1].shape)) if fine else {}),
                          max_abs_ort_vs_torch=err_ort, max_abs_fused_vs_bn=err_fuse,
                          max_px_contract_vs_train_decode=err_dec, **info)))
    if size_mb > 15:
        print("export: model file exceeds 15 MB", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
