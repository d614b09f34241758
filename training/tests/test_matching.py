"""Matching/targets and the export offset, without torch: targets decode back to the GT."""

import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from aerograsp_train import anchors as A  # noqa: E402
from aerograsp_train import decode as D  # noqa: E402
from aerograsp_train.data import Matcher, crop_offsets, difficult_mask, flip_boxes  # noqa: E402
from aerograsp_train.geometry import rotated_iou  # noqa: E402

SIZES = [[13, 5], [24, 6], [20, 9], [40, 10], [29, 14], [48, 18], [75, 27], [104, 42], [179, 65]]


def test_grid_of_the_contract_input():
    assert A.grid_size(240, 424) == (14, 26)
    assert A.grid_size(160, 288) == (9, 17)


def test_targets_decode_back_to_the_gt_and_best_anchor_overlaps():
    m = Matcher(SIZES, (240, 424))
    gts = np.array([[200.0, 120.0, 60.0, 20.0, 2.9], [50.0, 40.0, 14.0, 12.5, 0.4]])
    pos, tgt, tmask, gti, near, ignore = m.match(gts, np.array([True, False]))
    assert not (near & pos).any() and near.sum() > 0 and not ignore.any()
    for a in np.nonzero(near)[0][:20]:
        assert max(rotated_iou(m.anchors[a], g) for g in gts) >= 0.3 - 1e-6
    assert pos.sum() >= 2
    for a in np.nonzero(pos)[0]:
        an, t, g = m.anchors[a], tgt[a], gts[gti[a]]
        dec = [an[0] + t[0] * an[2], an[1] + t[1] * an[3], an[2] * math.exp(t[2]), an[3] * math.exp(t[3]),
               (an[4] + t[4]) % math.pi]
        np.testing.assert_allclose(dec[:4], g[:4], atol=1e-4)
        assert abs(((dec[4] - g[4] + math.pi / 2) % math.pi) - math.pi / 2) < 1e-5
        assert -math.pi / 2 < t[4] <= math.pi / 2
        assert rotated_iou(an, g) > 0.2
    assert set(tmask[pos & (gti == 1)]) == {0.0}
    assert set(tmask[pos & (gti == 0)]) == {1.0}


def test_a_difficult_gt_gets_no_positive_and_its_anchors_are_ignored():
    m = Matcher(SIZES, (240, 424))
    gts = np.array([[200.0, 120.0, 60.0, 20.0, 2.9], [80.0, 60.0, 40.0, 12.0, 0.4]])
    valid = np.array([True, True])
    pos0, _, _, gti0, near0, ign0 = m.match(gts, valid)
    pos, _, _, gti, near, ign = m.match(gts, valid, np.array([False, True]))
    assert not ign0.any()
    assert set(gti[pos]) == {0}, "the hidden bottle must not get positives"
    assert (pos == (pos0 & (gti0 == 0))).all(), "the visible bottle's positives are unchanged"
    assert ign.sum() > 0 and not (ign & pos).any()
    for a in np.nonzero(ign)[0]:
        assert rotated_iou(m.anchors[a], gts[1]) >= 0.3 - 1e-6
    # near only describes visible GTs now; the hidden one's neighbourhood moved to ignore
    assert not (near & ign & ~near0).any()


def test_min_pos_tops_a_small_bottle_up_and_leaves_a_large_one_alone():
    small = np.array([[100.0, 60.0, 13.0, 5.0, 0.7]])
    large = np.array([[200.0, 120.0, 120.0, 45.0, 0.0]])
    one, three = Matcher(SIZES, (240, 424)), Matcher(SIZES, (240, 424), min_pos=3)
    p1 = one.match(small, np.array([True]))[0]
    p3, tgt, _, gti, _, _ = three.match(small, np.array([True]))
    assert p1.sum() == 1 and p3.sum() == 3 and (p3 | p1).sum() == 3, "the best anchor stays and two join it"
    cand, iou = three.ious(small[0])
    by_iou = dict(zip(cand, iou))
    assert sorted(by_iou[a] for a in np.nonzero(p3)[0]) == sorted(iou)[-3:], "the next best by IoU join"
    assert (gti[p3] == 0).all()
    assert (one.match(large, np.array([True]))[0] == three.match(large, np.array([True]))[0]).all()


def test_difficult_mask_reads_visible_frac_and_defaults_to_visible():
    bottles = [{"visible_frac": 0.0}, {"visible_frac": 0.49}, {"visible_frac": 0.5}, {}, None]
    assert difficult_mask(bottles, 5).tolist() == [True, True, False, False, False]
    assert difficult_mask(None, 2).tolist() == [False, False]


def test_export_offset_moves_train_offsets_onto_contract_anchors():
    fh, fw = 14, 26
    off = A.export_offsets(SIZES, fh, fw).reshape(81, 6, fh, fw)
    ta, ca = A.train_anchors(SIZES, fh, fw), A.contract_anchors(SIZES, fh, fw)
    raw = np.random.default_rng(0).normal(0, 0.3, (81, 6, fh, fw))
    cx_train = ta[..., 0] + raw[:, 0] * ta[..., 2]
    aj = A.anchors_json(SIZES, fh, fw)
    boxes, _ = D.decode_all((raw + off).reshape(1, 486, fh, fw), aj)
    np.testing.assert_allclose(boxes[:, 0], cx_train.reshape(-1), atol=1e-3)
    np.testing.assert_allclose(ca[..., 0], D.anchor_table(aj)[..., 0])


def test_crops_contain_their_boxes_and_flip_mirrors_angle():
    b = np.array([[100.0, 100.0, 40.0, 10.0, 0.3]])
    offs = crop_offsets(b)
    assert offs and all(oy % 16 == 0 and ox % 16 == 0 for oy, ox in offs)
    assert crop_offsets(np.array([[212.0, 120.0, 400.0, 20.0, 0.0]])) == []
    f = flip_boxes(b, 424)
    np.testing.assert_allclose(f[0], [324.0, 100.0, 40.0, 10.0, math.pi - 0.3])


def test_fine_level_grid_centres_and_its_place_after_the_coarse_anchors():
    assert A.fine_grid_size(240, 424) == (29, 52) and A.fine_grid_size(160, 288) == (19, 35)
    m = Matcher(SIZES, (240, 424), fine=True)
    n_coarse = 81 * 14 * 26
    assert len(m.anchors) == n_coarse + 36 * 29 * 52
    fine = m.anchors[n_coarse:].reshape(36, 29, 52, 5)
    assert fine[0, 0, 0, 0] == 7.5 and fine[0, 3, 5, 0] == 8 * 5 + 7.5 and fine[0, 3, 5, 1] == 8 * 3 + 7.5
    np.testing.assert_allclose(fine[9 * 3 + 2, 0, 0, 2:], [40, 10, 2 * math.pi / 9])  # size 3, angle 2
    # a crop offset by a multiple of 16 sees the same fine anchors shifted, as the coarse ones
    c = Matcher(SIZES, (160, 288), fine=True).anchors[81 * 9 * 17:].reshape(36, 19, 35, 5)
    np.testing.assert_allclose(c[:, :, :, 2:], fine[:, :19, :35, 2:])


def test_a_small_bottle_takes_fine_positives_and_a_large_one_keeps_coarse_ones():
    m = Matcher(SIZES, (240, 424), fine=True, min_pos=3)
    n_coarse = 81 * 14 * 26
    # on a fine anchor centre, 8 px from the nearest coarse centres in x and y (the worst case at stride 16)
    gts = np.array([[103.5, 55.5, 14.0, 5.0, 0.05], [250.0, 150.0, 150.0, 55.0, 1.0]])
    pos, tgt, _, gti, _, _ = m.match(gts, np.array([True, True]))
    small, large = np.nonzero(pos & (gti == 0))[0], np.nonzero(pos & (gti == 1))[0]
    assert len(small) >= 3 and (small >= n_coarse).all()
    assert len(large) >= 1 and (large < n_coarse).all()
    best = max(rotated_iou(m.anchors[a], gts[0]) for a in small)
    coarse_best = max(rotated_iou(a, gts[0]) for a in m.anchors[:n_coarse])
    assert best > coarse_best + 0.2, (best, coarse_best)
    for a in small:  # targets still decode back to the GT
        an, t = m.anchors[a], tgt[a]
        np.testing.assert_allclose([an[0] + t[0] * an[2], an[1] + t[1] * an[3]], gts[0][:2], atol=1e-4)


def test_fine_export_offsets_and_decode_follow_the_coarse_rows():
    fh, fw = 14, 26
    fh8, fw8 = A.fine_grid_size(240, 424)
    fs = A.fine_sizes(SIZES)
    aj = A.anchors_json(SIZES, fh, fw, fine=True)
    assert aj["fine"] == {"sizes_px": [[float(w), float(h)] for w, h in fs], "grid": [fh8, fw8]}
    rng = np.random.default_rng(1)
    raw = rng.normal(0, 0.3, (81 * 6, fh, fw))
    raw8 = rng.normal(0, 0.3, (36 * 6, fh8, fw8))
    preds = raw + A.export_offsets(SIZES, fh, fw)
    preds8 = raw8 + A.export_offsets(fs, fh8, fw8, A.FINE_STRIDE, A.FINE_OFFSET_PX)
    boxes, scores = D.decode_all((preds[None], preds8[None]), aj)
    n = 81 * fh * fw
    assert boxes.shape == (n + 36 * fh8 * fw8, 5)
    only, _ = D.decode_all(preds[None], A.anchors_json(SIZES, fh, fw))
    np.testing.assert_allclose(boxes[:n], only)
    ta = A.train_anchors(fs, fh8, fw8, A.FINE_STRIDE, A.FINE_OFFSET_PX)
    p = raw8.reshape(36, 6, fh8, fw8)
    np.testing.assert_allclose(boxes[n:, 0], (ta[..., 0] + p[:, 0] * ta[..., 2]).reshape(-1), atol=1e-3)
    np.testing.assert_allclose(boxes[n:, 1], (ta[..., 1] + p[:, 1] * ta[..., 3]).reshape(-1), atol=1e-3)
    for bad, msg in [((preds[None], preds8[None]), "no \"fine\" level"), (preds[None], "preds_fine is missing")]:
        with __import__("pytest").raises(ValueError, match=msg):
            D.decode_all(bad, A.anchors_json(SIZES, fh, fw, fine=isinstance(bad, np.ndarray)))


def test_spread_draws_evenly_across_the_items_and_never_more_than_asked():
    from aerograsp_train.data import spread

    items = list(range(100))
    assert spread(items, 4) == [0, 25, 50, 75]
    assert spread(items, 20, start=1)[:3] == [1, 6, 11] and len(spread(items, 20, start=1)) == 20
    assert spread(items[:3], 10) == [0, 1, 2]
    assert spread([], 5) == []
