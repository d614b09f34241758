//! Greedy non-maximum suppression over oriented boxes, with the overlap measure chosen by
//! [`IouKind`] (the paper's cheap IoU* or the exact polygon IoU).
//!
//! Textbook greedy: walk the candidates best first and keep one when its overlap with every box
//! kept so far is at most the threshold. A suppressed box suppresses nothing (unlike SqueezeDet's
//! `util.nms` and Ultralytics' Fast-NMS, reference oriented-detection.md §1/§3), so the result does
//! not depend on boxes that are not in it. The Python reference decode does the same.

use super::decode::Detection;
use super::iou::IouKind;

/// Keeps from `sorted` (best score first) the boxes that overlap no better-kept box by more than
/// `iou_threshold`, appending them to `kept` (cleared first; reused to avoid allocating).
pub fn nms_into(
    sorted: &[Detection],
    iou_threshold: f64,
    kind: IouKind,
    kept: &mut Vec<Detection>,
) {
    kept.clear();
    for cand in sorted {
        if kept
            .iter()
            .all(|k| kind.iou(&k.obb, &cand.obb) <= iou_threshold)
        {
            kept.push(*cand);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::obb::Obb;

    fn det(cx: f64, theta: f64, score: f64) -> Detection {
        Detection {
            obb: Obb::new(cx, 50.0, 40.0, 10.0, theta),
            score,
            anchor: 0,
        }
    }

    #[test]
    fn suppresses_overlaps_and_keeps_separate_boxes() {
        let sorted = [
            det(100.0, 0.0, 0.9),
            det(102.0, 0.05, 0.8),
            det(300.0, 0.0, 0.7),
            det(100.0, 1.5, 0.6),
        ];
        let mut kept = Vec::new();
        nms_into(&sorted, 0.4, IouKind::Exact, &mut kept);
        let scores: Vec<f64> = kept.iter().map(|d| d.score).collect();
        // The crossing box (θ ≈ 86° apart) overlaps the first one by ~1/7 only: it stays.
        assert_eq!(scores, vec![0.9, 0.7, 0.6]);
    }

    #[test]
    fn a_suppressed_box_does_not_suppress() {
        // b overlaps a and c; a suppresses b, then c only overlaps b, so c stays.
        let sorted = [
            det(100.0, 0.0, 0.9),
            det(120.0, 0.0, 0.8),
            det(140.0, 0.0, 0.7),
        ];
        let mut kept = Vec::new();
        nms_into(&sorted, 0.3, IouKind::Exact, &mut kept);
        assert_eq!(kept.len(), 2);
        assert_eq!(kept[1].score, 0.7);
    }

    #[test]
    fn the_iou_kind_matters_near_the_angle_seam() {
        // 1° and 179°: nearly the same box; IoU* with the folded angle suppresses it too.
        let sorted = [
            det(100.0, 1f64.to_radians(), 0.9),
            det(100.0, 179f64.to_radians(), 0.8),
        ];
        for kind in [IouKind::Exact, IouKind::Approx] {
            let mut kept = Vec::new();
            nms_into(&sorted, 0.5, kind, &mut kept);
            assert_eq!(kept.len(), 1, "{}", kind.name());
        }
        // Same centre, 60° apart: IoU* = 1·(1 − 1/3) suppresses, the exact IoU (≈0.2) does not.
        let sorted = [det(100.0, 0.0, 0.9), det(100.0, 60f64.to_radians(), 0.8)];
        let mut kept = Vec::new();
        nms_into(&sorted, 0.5, IouKind::Approx, &mut kept);
        assert_eq!(kept.len(), 1);
        nms_into(&sorted, 0.5, IouKind::Exact, &mut kept);
        assert_eq!(kept.len(), 2);
    }
}
