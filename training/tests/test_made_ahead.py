"""train.py's MadeAhead: batches made in forked worker processes are the batches one thread makes
(test venv: numpy, shapely, pillow; no torch)."""

import json
import os
import sys

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from aerograsp_train.data import BatchMaker, ShardIndex  # noqa: E402
from train import MadeAhead  # noqa: E402

SIZES = [[20 + 10 * s, 8 + 2 * s] for s in range(9)]


def tiny_shard(root):
    d = root / "shard_00000"
    d.mkdir(parents=True)
    rng = np.random.default_rng(3)
    images = []
    for i in range(6):
        name = f"img_{i:04d}.jpg"
        Image.fromarray(rng.integers(0, 255, (240, 424, 3), dtype=np.uint8)).save(d / name)
        boxes = [[100.0 + 30 * i, 120.0, 40.0, 12.0, 0.3 * i]] if i % 3 else []
        images.append(dict(file=name, boxes=boxes, angle_valid=[True] * len(boxes)))
    (d / "labels.json").write_text(json.dumps(dict(images=images)))


def test_worker_batches_equal_the_single_thread_ones(tmp_path):
    tiny_shard(tmp_path)
    maker = BatchMaker(ShardIndex(str(tmp_path)), SIZES, batch=3, seed=7, full_every=2)
    want = [maker.make(s) for s in (5, 6, 7)]
    ahead = MadeAhead(maker, 2, 5)
    try:
        got = [ahead.take(s) for s in (5, 6, 7)]
    finally:
        ahead.close()
    for w, g in zip(want, got):
        assert w["full"] == g["full"]
        for key in ("image", "pos", "target", "theta_mask", "near", "ignore", "anchors"):
            np.testing.assert_array_equal(w[key], g[key], err_msg=key)
    assert [w["full"] for w in want] == [True, False, True]  # both kinds of batch were compared
