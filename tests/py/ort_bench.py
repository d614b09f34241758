"""onnxruntime timing peer for `aerograsp bench detect` (the cross-check engine, not the product).

Times `session.run` of MODEL on one fixed random input with intra-op THREADS threads, and prints
one JSON line: {"engine", "version", "threads", "median_ms", "p99_ms", "iterations"}.

    .venv/bin/python tests/py/ort_bench.py models/rotation_squeezedet.onnx --threads 2
"""

import argparse
import json
import math
import time

import numpy as np
import onnxruntime as ort


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    a = ap.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    shape = [d if isinstance(d, int) else 1 for d in inp.shape]
    x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    times = []
    for i in range(a.warmup + a.iterations):
        t0 = time.perf_counter()
        sess.run(None, {inp.name: x})
        dt = (time.perf_counter() - t0) * 1e3
        if i >= a.warmup:
            times.append(dt)
    times.sort()
    n = len(times)
    median = times[n // 2] if n % 2 else (times[n // 2 - 1] + times[n // 2]) / 2
    p99 = times[min(n, max(1, math.ceil(0.99 * n))) - 1]
    print(json.dumps({"engine": "onnxruntime", "version": ort.__version__, "threads": a.threads,
                      "median_ms": median, "p99_ms": p99, "iterations": n}))


if __name__ == "__main__":
    main()
