"""scene.visible_fractions: a bottle in plain view counts as whole, one behind a box as hidden, and
measuring changes nothing in the scene (the rendered image stays the same)."""

import os
import sys

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported, as scene.py does
pytest.importorskip("mujoco")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from aerograsp_train import scene  # noqa: E402


@pytest.fixture(scope="module")
def shard():
    sc = scene.ShardScene(4242)
    yield sc
    sc.close()


def _image_with_a_bottle(sc):
    for i in range(40):
        rgb, lab = sc.render(np.random.default_rng([4242, i]))
        if lab["boxes"] and lab["bottles"][0]["visible_frac"] > 0.99:
            return lab
    raise AssertionError("no image with a bottle in plain view in 40 draws")


def test_plain_view_is_whole_and_a_box_in_front_hides_it(shard):
    lab = _image_with_a_bottle(shard)
    m = shard.model
    assert all(0.0 <= b["visible_frac"] <= 1.0 for b in lab["bottles"])
    before = m.body_pos.copy()
    shard.renderer.update_scene(shard.data, camera=0)
    img_before = shard.renderer.render().copy()
    assert shard.visible_fractions(len(lab["boxes"]))[0] == pytest.approx(lab["bottles"][0]["visible_frac"])
    seen, alone = shard.silhouette_pixels(len(lab["boxes"]))[0]
    assert seen == alone > 30
    np.testing.assert_array_equal(m.body_pos, before)
    shard.renderer.update_scene(shard.data, camera=0)
    np.testing.assert_array_equal(shard.renderer.render(), img_before)

    # a box halfway along the line of sight, a quarter of the distance across
    cam = m.cam_pos[0].copy()
    bottle = shard.data.xpos[shard.bid("bottle0")].copy()
    d = float(np.linalg.norm(bottle - cam))
    wall = shard.bid("wall0")
    m.body_pos[wall] = (cam + bottle) / 2
    m.body_quat[wall] = [1, 0, 0, 0]
    m.geom_size[shard.gid("wall0")] = [d / 4] * 3
    try:
        seen, alone = shard.silhouette_pixels(len(lab["boxes"]))[0]
        assert alone > 30 and seen < 0.05 * alone, (seen, alone)
        assert shard.visible_fractions(len(lab["boxes"]))[0] < 0.05
    finally:
        m.body_pos[wall] = before[wall]
