//! Box voting after NMS (Gidaris & Komodakis 2015, "Object detection via a multi-region & semantic
//! segmentation-aware CNN model", §5): each kept box takes the score-weighted mean of every
//! candidate that overlaps it by more than the NMS threshold, itself included.
//!
//! Why: a bottle lights up several neighbouring anchors whose regressions err independently, and NMS
//! throws all but one away. Averaging them was measured on the validation split (training/data/val,
//! seeds never used for training or testing) before it was switched on: θ error median 3.86° →
//! 3.26°, AP@0.5 0.482 → 0.498 (training/README.md has the sweep).
//!
//! The mean of each parameter is the one that suits it: arithmetic for the centre, geometric for
//! the sides (they are regressed as logs), and for θ the doubled-angle circular mean, because θ and
//! θ + π are the same box (1° and 179° average to 0°, not 90°). Only the box moves; the score and
//! the anchor id stay those of the kept box. The Python decodes (training/aerograsp_train/decode.py,
//! tests/py/ref_decode.py) do the same and are checked against this one.

use super::calibrate::Support;
use super::decode::Detection;
use super::iou::IouKind;
use super::obb::{wrap_pi, Obb};

/// Sides below this are clamped before their log (a saturated `exp` can underflow to 0).
const MIN_SIDE_PX: f64 = 1e-9;

/// Replaces each box in `kept` by the vote of the boxes in `pool` (the candidates NMS saw, all
/// normalized) that overlap it by more than `iou_threshold`, measured with `kind`.
pub fn vote_in_place(
    kept: &mut [Detection],
    pool: &[Detection],
    iou_threshold: f64,
    kind: IouKind,
) {
    for det in kept.iter_mut() {
        det.obb = vote_one(&det.obb, pool, iou_threshold, kind).0;
    }
}

/// The voters' count and score sum of each box in `kept` (into `supports`, cleared first), and, when
/// `vote`, the vote itself as [`vote_in_place`]: one pass over the pool for both, since the score
/// calibration (`calibrate.rs`) reads the support of the boxes voting averages.
pub fn vote_and_support(
    kept: &mut [Detection],
    pool: &[Detection],
    iou_threshold: f64,
    kind: IouKind,
    vote: bool,
    supports: &mut Vec<Support>,
) {
    supports.clear();
    for det in kept.iter_mut() {
        let (voted, support) = vote_one(&det.obb, pool, iou_threshold, kind);
        if vote {
            det.obb = voted;
        }
        supports.push(support);
    }
}

fn vote_one(center: &Obb, pool: &[Detection], iou_threshold: f64, kind: IouKind) -> (Obb, Support) {
    let (mut sw, mut scx, mut scy, mut slw, mut slh, mut ssin, mut scos) =
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let mut voters = 0;
    for cand in pool {
        // The kept box itself is in the pool; IoU with itself is 1, so every vote has a voter.
        if kind.iou(center, &cand.obb) <= iou_threshold {
            continue;
        }
        let (b, wt) = (cand.obb, cand.score);
        voters += 1;
        sw += wt;
        scx += wt * b.cx;
        scy += wt * b.cy;
        slw += wt * b.w.max(MIN_SIDE_PX).ln();
        slh += wt * b.h.max(MIN_SIDE_PX).ln();
        ssin += wt * (2.0 * b.theta_rad).sin();
        scos += wt * (2.0 * b.theta_rad).cos();
    }
    let support = Support {
        voters,
        score_sum: sw,
    };
    if sw <= 0.0 || !sw.is_finite() {
        return (*center, support);
    }
    // Voters at right angles to each other cancel: the mean direction is then undefined, so the kept
    // box keeps its own.
    let theta_rad = if ssin.hypot(scos) > 1e-9 * sw {
        wrap_pi(0.5 * ssin.atan2(scos))
    } else {
        center.theta_rad
    };
    let voted = Obb::new(
        scx / sw,
        scy / sw,
        (slw / sw).exp(),
        (slh / sw).exp(),
        theta_rad,
    )
    .normalized();
    (if voted.is_finite() { voted } else { *center }, support)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(cx: f64, w: f64, theta_deg: f64, score: f64) -> Detection {
        Detection {
            obb: Obb::new(cx, 50.0, w, 10.0, theta_deg.to_radians()).normalized(),
            score,
            anchor: 7,
        }
    }

    fn voted(kept: Detection, pool: &[Detection], kind: IouKind) -> Detection {
        let mut k = [kept];
        vote_in_place(&mut k, pool, 0.4, kind);
        k[0]
    }

    #[test]
    fn a_lone_box_is_unchanged() {
        let a = det(100.0, 40.0, 30.0, 0.9);
        let far = det(300.0, 40.0, 30.0, 0.8);
        let v = voted(a, &[a, far], IouKind::Exact);
        assert!((v.obb.cx - 100.0).abs() < 1e-12 && (v.obb.w - 40.0).abs() < 1e-9);
        assert!((v.obb.theta_rad - 30f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn overlapping_boxes_average_by_score_and_keep_the_kept_score_and_anchor() {
        let a = det(100.0, 40.0, 10.0, 0.75);
        let mut b = det(104.0, 50.0, 14.0, 0.25);
        b.anchor = 99;
        let v = voted(a, &[a, b], IouKind::Exact);
        assert!((v.obb.cx - 101.0).abs() < 1e-9, "{:?}", v.obb);
        let w = (0.75 * 40f64.ln() + 0.25 * 50f64.ln()).exp();
        assert!((v.obb.w - w).abs() < 1e-9);
        assert!((v.obb.theta_rad.to_degrees() - 11.0).abs() < 0.01);
        assert_eq!((v.score, v.anchor), (0.75, 7));
    }

    #[test]
    fn theta_averages_across_the_seam() {
        // 178° and 4° with equal weights are one direction, 1° (not 91°).
        let a = det(100.0, 40.0, 178.0, 0.5);
        let b = det(100.0, 40.0, 4.0, 0.5);
        for kind in [IouKind::Exact, IouKind::Approx] {
            let t = voted(a, &[a, b], kind).obb.theta_rad.to_degrees();
            assert!((t - 1.0).abs() < 1e-6, "{}: {t}", kind.name());
        }
    }

    #[test]
    fn voters_at_right_angles_leave_the_kept_direction() {
        // Square boxes 90° apart overlap fully; their doubled angles cancel.
        let mut a = det(100.0, 20.0, 0.0, 0.5);
        a.obb.h = 20.0;
        let mut b = a;
        b.obb.theta_rad = 90f64.to_radians();
        let v = voted(a, &[a, b], IouKind::Exact);
        assert_eq!(v.obb.theta_rad, a.obb.theta_rad);
        assert!(v.obb.is_finite());
    }

    #[test]
    fn support_counts_the_voters_with_or_without_the_vote() {
        let a = det(100.0, 40.0, 10.0, 0.75);
        let b = det(104.0, 50.0, 14.0, 0.25);
        let far = det(300.0, 40.0, 10.0, 0.5);
        let pool = [a, b, far];
        for vote in [true, false] {
            let mut kept = [a, far];
            let mut sup = vec![Support::default(); 5];
            vote_and_support(&mut kept, &pool, 0.4, IouKind::Exact, vote, &mut sup);
            assert_eq!(sup.iter().map(|s| s.voters).collect::<Vec<_>>(), vec![2, 1]);
            assert!(
                (sup[0].score_sum - 1.0).abs() < 1e-12 && (sup[1].score_sum - 0.5).abs() < 1e-12
            );
            assert_eq!(kept[0].obb == a.obb, !vote, "vote={vote}");
        }
    }
}
