//! Decoding the detector's `preds` tensor into scored oriented boxes (docs/CONTRACTS.md,
//! "Detector model"), and the anchor table from `anchors.json` that goes with the model.
//!
//! Layout: `preds` is NCHW `1×486×Fh×Fw`; channel `c = k·6 + f` for anchor `k = s·9 + a` (size `s`,
//! angle `a`) and field `f` = (v_x, v_y, v_w, v_h, v_θ, conf_logit). A flat anchor id is
//! `k·Fh·Fw + i·Fw + j` (channel-major, the order the confidence plane is stored in); ties in
//! score are broken by the lower id, as in the Python reference, so both pick the same top-N.
//!
//! The fine level (optional, anchors.json `fine`): a model may have a second output `preds_fine`,
//! `1×(n·9·6)×Fh8×Fw8`, the same fields for its `n` sizes × the 9 angles on a finer grid, with
//! centres by the same formula on that grid. Its ids follow the coarse ones
//! (`81·Fh·Fw + k·Fh8·Fw8 + i·Fw8 + j`), and top-N, NMS and voting run over both levels at once.
//!
//! Order of work, for speed: only the confidence plane is read for all 29,484 anchors (83,772 with
//! the fine level), and a logit that cannot reach the score threshold is dropped right there: the
//! top-N of the survivors is the thresholded top-N of all (every anchor ranked above a survivor
//! survives too), but at threshold 0.5 the select runs over tens of anchors, not all of them. The
//! best `top_n` logits (sigmoid is monotonic) are then thresholded exactly, decoded and handed to NMS, and NMS's
//! survivors to box voting (`vote.rs`), then to the score calibration where anchors.json has one
//! for the IoU in use (`score_calibration` for the exact IoU, `score_calibration_approx` for IoU*:
//! the voter features depend on which IoU counts the voters; `calibrate.rs`). Its candidates
//! start at its own raw-score floor, 0.05, so the select then runs over more anchors: decode+NMS 0.17 → 0.50 ms, docs/detector-performance.md). Boxes are normalized (w = long side, θ in [0, π)) and not
//! clipped to the image: clipping an oriented box changes its shape, and a bottle cut by the border
//! still has its true centre outside.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::calibrate::{CalibrationFile, ScoreCalibration, Support};
use super::error::VisionError;
use super::iou::IouKind;
use super::nms::nms_into;
use super::obb::{wrap_pi, Obb};
use super::vote::vote_and_support;

pub const SIZES: usize = 9;
pub const ANGLES: usize = 9;
pub const ANCHORS_PER_CELL: usize = SIZES * ANGLES;
pub const FIELDS: usize = 6;
pub const PREDS_CHANNELS: usize = ANCHORS_PER_CELL * FIELDS;

/// One scored box. `anchor` is the flat anchor id it came from (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Detection {
    pub obb: Obb,
    pub score: f64,
    pub anchor: usize,
}

/// Post-processing knobs (CLI flags / detector config).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecodeConfig {
    /// Minimum score to keep a box: sigmoid(conf_logit) after the top-N cut, or, for a model with a
    /// score calibration, the calibrated score after NMS (candidates then come from the
    /// calibration's own `candidate_min_score`).
    pub score_threshold: f64,
    /// How many best-scoring anchors are decoded at all (SqueezeDet's TOP_N_DETECTION = 64).
    pub top_n: usize,
    /// NMS drops a box that overlaps a kept one by more than this (SqueezeDet's NMS_THRESH = 0.4).
    pub nms_iou: f64,
    pub iou: IouKind,
    /// Box voting after NMS (`vote.rs`): each kept box becomes the score-weighted mean of the
    /// candidates overlapping it by more than `nms_iou`.
    pub vote: bool,
}

impl Default for DecodeConfig {
    fn default() -> Self {
        Self {
            // The committed model's calibrated scores: F1 on the validation split is flat from 0.25
            // to 0.45 (0.673-0.681), and 0.4 has fewer false positives than the top at 0.31
            // (training/README.md, "Session 11"); SqueezeDet's raw-score default was 0.5.
            score_threshold: 0.4,
            top_n: 64,
            nms_iou: 0.4,
            iou: IouKind::Exact,
            vote: true,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AnchorsFile {
    sizes_px: Vec<[f64; 2]>,
    angles_rad: Vec<f64>,
    input: [usize; 2],
    grid: [usize; 2],
    mean: [f32; 3],
    std: [f32; 3],
    #[serde(default)]
    fine: Option<FineFile>,
    #[serde(default)]
    score_calibration: Option<CalibrationFile>,
    #[serde(default)]
    score_calibration_approx: Option<CalibrationFile>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FineFile {
    sizes_px: Vec<[f64; 2]>,
    grid: [usize; 2],
}

/// The optional finer level of anchors (the module doc): its sizes × the 9 angles on its own grid.
#[derive(Debug, Clone, PartialEq)]
pub struct FineLevel {
    /// (w, h) in pixels of the network input, w ≥ h; 1 to 9 of them.
    pub sizes_px: Vec<(f64, f64)>,
    /// Its output grid (Fh8, Fw8), e.g. (29, 52).
    pub grid_hw: (usize, usize),
}

impl FineLevel {
    pub fn anchors_per_cell(&self) -> usize {
        self.sizes_px.len() * ANGLES
    }

    /// The `preds_fine` shape: [1, n·9·6, Fh8, Fw8].
    pub fn preds_shape(&self) -> [usize; 4] {
        [
            1,
            self.anchors_per_cell() * FIELDS,
            self.grid_hw.0,
            self.grid_hw.1,
        ]
    }

    pub fn anchor_count(&self) -> usize {
        self.anchors_per_cell() * self.grid_hw.0 * self.grid_hw.1
    }
}

fn parse_size(field: &str, n: usize, [w, h]: [f64; 2]) -> Result<(f64, f64), String> {
    if w.is_finite() && h.is_finite() && h > 0.0 && w >= h {
        Ok((w, h))
    } else {
        Err(format!("{field}[{n}] = [{w}, {h}]: want finite w ≥ h > 0"))
    }
}

/// The anchor table and input normalization that belong to one model file.
#[derive(Debug, Clone, PartialEq)]
pub struct Anchors {
    /// (w, h) in pixels of the network input, w ≥ h.
    pub sizes_px: [(f64, f64); SIZES],
    pub angles_rad: [f64; ANGLES],
    /// Network input (height, width), e.g. (240, 424).
    pub input_hw: (usize, usize),
    /// Output grid (Fh, Fw), e.g. (14, 26).
    pub grid_hw: (usize, usize),
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// The second, finer level, where the model has one.
    pub fine: Option<FineLevel>,
    /// The score calibration fitted for this model with exact-IoU NMS and voting (`calibrate.rs`),
    /// where it has one.
    pub calibration: Option<ScoreCalibration>,
    /// The one fitted with IoU* NMS and voting (anchors.json `score_calibration_approx`).
    pub calibration_approx: Option<ScoreCalibration>,
    /// Where it was read from, for error messages.
    pub path: PathBuf,
}

impl Anchors {
    pub fn load(path: &Path) -> Result<Self, VisionError> {
        let err = |message: String| VisionError::Anchors {
            path: path.to_path_buf(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(format!("cannot read: {e}")))?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, VisionError> {
        let err = |message: String| VisionError::Anchors {
            path: path.to_path_buf(),
            message,
        };
        let f: AnchorsFile =
            serde_json::from_str(text).map_err(|e| err(format!("invalid json: {e}")))?;
        if f.sizes_px.len() != SIZES {
            return Err(err(format!(
                "sizes_px has {} entries, the contract wants {SIZES}",
                f.sizes_px.len()
            )));
        }
        if f.angles_rad.len() != ANGLES {
            return Err(err(format!(
                "angles_rad has {} entries, the contract wants {ANGLES}",
                f.angles_rad.len()
            )));
        }
        let mut sizes_px = [(0.0, 0.0); SIZES];
        for (n, wh) in f.sizes_px.iter().copied().enumerate() {
            sizes_px[n] = parse_size("sizes_px", n, wh).map_err(err)?;
        }
        let fine = match &f.fine {
            None => None,
            Some(ff) => {
                if ff.sizes_px.is_empty() || ff.sizes_px.len() > SIZES {
                    return Err(err(format!(
                        "fine.sizes_px has {} entries, want 1 to {SIZES}",
                        ff.sizes_px.len()
                    )));
                }
                if ff.grid.contains(&0) {
                    return Err(err(format!(
                        "fine.grid [{}, {}] must be positive",
                        ff.grid[0], ff.grid[1]
                    )));
                }
                let sizes = (ff.sizes_px.iter().copied().enumerate())
                    .map(|(n, wh)| parse_size("fine.sizes_px", n, wh))
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(err)?;
                Some(FineLevel {
                    sizes_px: sizes,
                    grid_hw: (ff.grid[0], ff.grid[1]),
                })
            }
        };
        let mut angles_rad = [0.0; ANGLES];
        for (n, a) in f.angles_rad.iter().copied().enumerate() {
            if !a.is_finite() {
                return Err(err(format!("angles_rad[{n}] = {a} is not finite")));
            }
            angles_rad[n] = a;
        }
        if f.input.contains(&0) || f.grid.contains(&0) {
            return Err(err(format!(
                "input [{}, {}] and grid [{}, {}] must be positive",
                f.input[0], f.input[1], f.grid[0], f.grid[1]
            )));
        }
        if let Some(n) = f.std.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(err(format!("std[{n}] = {} must be positive", f.std[n])));
        }
        if let Some(n) = f.mean.iter().position(|m| !m.is_finite()) {
            return Err(err(format!("mean[{n}] is not finite")));
        }
        let calibration = (f.score_calibration.as_ref())
            .map(|c| ScoreCalibration::from_file(c, "score_calibration"))
            .transpose()
            .map_err(err)?;
        let calibration_approx = (f.score_calibration_approx.as_ref())
            .map(|c| ScoreCalibration::from_file(c, "score_calibration_approx"))
            .transpose()
            .map_err(err)?;
        Ok(Self {
            sizes_px,
            angles_rad,
            input_hw: (f.input[0], f.input[1]),
            grid_hw: (f.grid[0], f.grid[1]),
            mean: f.mean,
            std: f.std,
            fine,
            calibration,
            calibration_approx,
            path: path.to_path_buf(),
        })
    }

    /// The `preds` shape this table expects: [1, 486, Fh, Fw].
    pub fn preds_shape(&self) -> [usize; 4] {
        [1, PREDS_CHANNELS, self.grid_hw.0, self.grid_hw.1]
    }

    /// Anchors of the coarse level.
    pub fn coarse_count(&self) -> usize {
        ANCHORS_PER_CELL * self.grid_hw.0 * self.grid_hw.1
    }

    /// Anchors of both levels.
    pub fn anchor_count(&self) -> usize {
        self.coarse_count() + self.fine.as_ref().map_or(0, FineLevel::anchor_count)
    }

    /// The score calibration that post-processing with `iou` applies: the one fitted with that
    /// IoU, else (IoU* on a file fitted with the exact IoU only, which `calibration_caveat` warns
    /// about) the exact one.
    pub fn calibration_for(&self, iou: IouKind) -> Option<&ScoreCalibration> {
        match iou {
            IouKind::Exact => self.calibration.as_ref(),
            IouKind::Approx => self
                .calibration_approx
                .as_ref()
                .or(self.calibration.as_ref()),
        }
    }
}

/// SqueezeDet's safe_exp: exp(x) up to 1, then linear (e·x) so a wild delta cannot overflow.
pub fn safe_exp(x: f64) -> f64 {
    if x <= 1.0 {
        x.exp()
    } else {
        std::f64::consts::E * x
    }
}

pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// A logit below this cannot score `threshold` or more: the inverse sigmoid, lowered by a margin
/// far above f32 rounding so the exact score test after the top-N cut stays the one that decides.
fn min_logit_for(threshold: f64) -> f32 {
    // NaN included: no threshold means every logit passes
    if threshold.is_nan() || threshold <= 0.0 {
        return f32::NEG_INFINITY;
    }
    if threshold >= 1.0 {
        return 30.0; // sigmoid rounds to 1.0 in f64 only from a logit of ~37 on
    }
    ((threshold / (1.0 - threshold)).ln() - 1e-3) as f32
}

/// Decodes `preds` frame after frame, reusing its buffers (no allocation once warm).
#[derive(Debug)]
pub struct Decoder {
    anchors: Anchors,
    candidates: Vec<(f32, usize)>,
    boxes: Vec<Detection>,
    kept: Vec<Detection>,
    supports: Vec<Support>,
}

fn by_score_then_id(a: &(f32, usize), b: &(f32, usize)) -> Ordering {
    b.0.partial_cmp(&a.0)
        .unwrap_or(Ordering::Equal)
        .then(a.1.cmp(&b.1))
}

/// Why these settings do not fit this model's score calibration, where they do not: a file whose
/// only fit is for the other IoU. Used with IoU*, the exact-IoU fit sees other voters, so its
/// scores drift off the fit; used with the exact IoU, an IoU*-only file is not applied at all.
pub fn calibration_caveat(anchors: &Anchors, cfg: &DecodeConfig) -> Option<String> {
    let path = anchors.path.display();
    match (
        cfg.iou,
        anchors.calibration.is_some(),
        anchors.calibration_approx.is_some(),
    ) {
        (IouKind::Approx, true, false) => Some(format!(
            "iou = approx, but {path} has no score_calibration_approx, and its score_calibration \
             was fitted on exact-IoU voters: its scores are off the fit (use iou = exact, or \
             fit one with training/calibrate.py --iou approx)"
        )),
        (IouKind::Exact, false, true) => Some(format!(
            "iou = exact, but {path} has only score_calibration_approx (fitted on IoU* voters): \
             the scores and the threshold are the raw ones (fit score_calibration with \
             training/calibrate.py)"
        )),
        _ => None,
    }
}

impl Decoder {
    pub fn new(anchors: Anchors) -> Self {
        let n = anchors.anchor_count();
        Self {
            anchors,
            candidates: Vec::with_capacity(n),
            boxes: Vec::new(),
            kept: Vec::new(),
            supports: Vec::new(),
        }
    }

    pub fn anchors(&self) -> &Anchors {
        &self.anchors
    }

    /// The box anchor `id` predicts from its six fields (no score threshold, no NMS). `preds_fine`
    /// is needed for the ids of the fine level (None there: None).
    pub fn decode_anchor(
        &self,
        preds: &[f32],
        preds_fine: Option<&[f32]>,
        id: usize,
    ) -> Option<Obb> {
        let n_coarse = self.anchors.coarse_count();
        let (data, grid, sizes, id) = if id < n_coarse {
            (preds, self.anchors.grid_hw, &self.anchors.sizes_px[..], id)
        } else {
            let fine = self.anchors.fine.as_ref()?;
            (preds_fine?, fine.grid_hw, &fine.sizes_px[..], id - n_coarse)
        };
        let (fh, fw) = grid;
        let (ih, iw) = self.anchors.input_hw;
        let hw = fh * fw;
        let (k, cell) = (id / hw, id % hw);
        let (i, j) = (cell / fw, cell % fw);
        let (s, a) = (k / ANGLES, k % ANGLES);
        let &(w_a, h_a) = sizes.get(s)?;
        let v = |f: usize| data.get((k * FIELDS + f) * hw + cell).map(|&x| x as f64);
        let cx_a = (j as f64 + 0.5) * iw as f64 / fw as f64;
        let cy_a = (i as f64 + 0.5) * ih as f64 / fh as f64;
        let theta_a = self.anchors.angles_rad[a];
        Some(
            Obb {
                cx: cx_a + v(0)? * w_a,
                cy: cy_a + v(1)? * h_a,
                w: w_a * safe_exp(v(2)?),
                h: h_a * safe_exp(v(3)?),
                theta_rad: wrap_pi(theta_a + v(4)?),
            }
            .normalized(),
        )
    }

    /// Pushes (logit, id) of every anchor of one level whose logit is at least `min_logit` (NaN
    /// never is).
    fn push_candidates(
        &mut self,
        data: &[f32],
        per_cell: usize,
        hw: usize,
        first_id: usize,
        min_logit: f32,
    ) {
        for k in 0..per_cell {
            let plane = &data[(k * FIELDS + FIELDS - 1) * hw..][..hw];
            for (cell, &logit) in plane.iter().enumerate() {
                if logit >= min_logit {
                    self.candidates.push((logit, first_id + k * hw + cell));
                }
            }
        }
    }

    /// Top-N by score, threshold, decode, NMS, then box voting when `cfg.vote`, then the score
    /// calibration where the model has one (re-sorted best first, `cfg.score_threshold` applied to
    /// the calibrated score). `preds` is the flat NCHW tensor; `preds_fine` the fine level's,
    /// exactly when anchors.json has one.
    pub fn decode(
        &mut self,
        preds: &[f32],
        preds_fine: Option<&[f32]>,
        cfg: &DecodeConfig,
    ) -> Result<&[Detection], VisionError> {
        let (fh, fw) = self.anchors.grid_hw;
        let hw = fh * fw;
        let want = PREDS_CHANNELS * hw;
        if preds.len() != want {
            return Err(VisionError::Preds(format!(
                "{} values, want {want} (1×{PREDS_CHANNELS}×{fh}×{fw})",
                preds.len()
            )));
        }
        let fine = match (&self.anchors.fine, preds_fine) {
            (None, None) => None,
            (Some(level), Some(data)) => {
                let shape = level.preds_shape();
                let want: usize = shape.iter().product();
                if data.len() != want {
                    return Err(VisionError::Preds(format!(
                        "preds_fine has {} values, want {want} (1×{}×{}×{})",
                        data.len(),
                        shape[1],
                        shape[2],
                        shape[3]
                    )));
                }
                Some((
                    data,
                    level.anchors_per_cell(),
                    level.grid_hw.0 * level.grid_hw.1,
                ))
            }
            (Some(_), None) => {
                return Err(VisionError::Preds(format!(
                    "{} has a fine level but the model gave no preds_fine",
                    self.anchors.path.display()
                )))
            }
            (None, Some(_)) => {
                return Err(VisionError::Preds(format!(
                    "the model gave preds_fine but {} has no fine level",
                    self.anchors.path.display()
                )))
            }
        };
        let floor = match self.anchors.calibration_for(cfg.iou) {
            Some(cal) => cal.candidate_min_score,
            None => cfg.score_threshold,
        };
        let min_logit = min_logit_for(floor);
        self.candidates.clear();
        self.push_candidates(preds, ANCHORS_PER_CELL, hw, 0, min_logit);
        if let Some((data, per_cell, hw8)) = fine {
            let first = self.anchors.coarse_count();
            self.push_candidates(data, per_cell, hw8, first, min_logit);
        }
        let top_n = cfg.top_n.min(self.candidates.len());
        if top_n == 0 {
            self.kept.clear();
            return Ok(&self.kept);
        }
        if self.candidates.len() > top_n {
            self.candidates
                .select_nth_unstable_by(top_n - 1, by_score_then_id);
            self.candidates.truncate(top_n);
        }
        self.candidates.sort_unstable_by(by_score_then_id);
        self.boxes.clear();
        for n in 0..self.candidates.len() {
            let (logit, id) = self.candidates[n];
            let score = sigmoid(logit as f64);
            if score < floor {
                break;
            }
            match self.decode_anchor(preds, preds_fine, id) {
                Some(obb) if obb.is_finite() => self.boxes.push(Detection {
                    obb,
                    score,
                    anchor: id,
                }),
                _ => {}
            }
        }
        nms_into(&self.boxes, cfg.nms_iou, cfg.iou, &mut self.kept);
        if cfg.vote || self.anchors.calibration_for(cfg.iou).is_some() {
            vote_and_support(
                &mut self.kept,
                &self.boxes,
                cfg.nms_iou,
                cfg.iou,
                cfg.vote,
                &mut self.supports,
            );
        }
        if let Some(cal) = self.anchors.calibration_for(cfg.iou) {
            for (det, &support) in self.kept.iter_mut().zip(&self.supports) {
                det.score = cal.score(&det.obb, det.score, support);
            }
            // Ties (equal calibrated scores) go to the lower anchor id, as NMS order would.
            self.kept.sort_unstable_by(|a, b| {
                (b.score.partial_cmp(&a.score))
                    .unwrap_or(Ordering::Equal)
                    .then(a.anchor.cmp(&b.anchor))
            });
            let threshold = cfg.score_threshold;
            self.kept.retain(|d| d.score >= threshold);
        }
        Ok(&self.kept)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// The test table's anchors.json: sizes 20×8, 30×10, …, the 9 angles, the 14×26 grid.
    fn test_anchors_json() -> serde_json::Value {
        let sizes: Vec<[f64; 2]> = (0..9)
            .map(|s| [20.0 + 10.0 * s as f64, 8.0 + 2.0 * s as f64])
            .collect();
        let angles: Vec<f64> = (0..9).map(|a| a as f64 * PI / 9.0).collect();
        serde_json::json!({
            "sizes_px": sizes, "angles_rad": angles, "input": [240, 424], "grid": [14, 26],
            "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]
        })
    }

    pub(crate) fn test_anchors() -> Anchors {
        let text = test_anchors_json().to_string();
        Anchors::parse(&text, Path::new("test-anchors.json")).unwrap()
    }

    fn index(k: usize, f: usize, i: usize, j: usize) -> usize {
        ((k * FIELDS + f) * 14 + i) * 26 + j
    }

    fn quiet_preds() -> Vec<f32> {
        let mut p = vec![0.0f32; PREDS_CHANNELS * 14 * 26];
        for k in 0..81 {
            for c in 0..14 * 26 {
                p[(k * FIELDS + 5) * 14 * 26 + c] = -10.0;
            }
        }
        p
    }

    #[test]
    fn one_hot_anchor_decodes_to_the_expected_box() {
        let mut d = Decoder::new(test_anchors());
        let mut p = quiet_preds();
        // Anchor size 2 (40×12), angle 3 (60°), cell row 5 col 7.
        let (k, i, j) = (2 * 9 + 3, 5, 7);
        for (f, v) in [
            (0, 0.25f32),
            (1, -0.5),
            (2, 0.5),
            (3, 2.0),
            (4, 0.1),
            (5, 3.0),
        ] {
            p[index(k, f, i, j)] = v;
        }
        let dets = d
            .decode(&p, None, &DecodeConfig::default())
            .unwrap()
            .to_vec();
        assert_eq!(dets.len(), 1);
        let b = dets[0].obb;
        let cx_a = 7.5 * 424.0 / 26.0;
        let cy_a = 5.5 * 240.0 / 14.0;
        assert!((b.cx - (cx_a + 0.25 * 40.0)).abs() < 1e-9);
        assert!((b.cy - (cy_a - 0.5 * 12.0)).abs() < 1e-9);
        // v_h = 2 is past safe_exp's knee (linear there): h = 12·2e ≈ 65.2 stays below w = 40·√e ≈ 65.9.
        assert!((b.w - 40.0 * 0.5f64.exp()).abs() < 1e-6, "{}", b.w);
        assert!(
            (b.h - 12.0 * 2.0 * std::f64::consts::E).abs() < 1e-6,
            "{}",
            b.h
        );
        assert!((b.theta_rad - (PI / 3.0 + 0.1)).abs() < 1e-6);
        assert!((dets[0].score - sigmoid(3.0)).abs() < 1e-9);
        assert_eq!(dets[0].anchor, k * 14 * 26 + i * 26 + j);
    }

    fn calibrated_anchors(cal: serde_json::Value) -> Result<Anchors, VisionError> {
        let mut v = test_anchors_json();
        v["score_calibration"] = cal;
        Anchors::parse(&v.to_string(), Path::new("cal-anchors.json"))
    }

    #[test]
    fn calibration_rescores_reorders_and_thresholds_the_calibrated_score() {
        // Score = sigmoid(2·ln(voters) − 1): a box backed by 3 candidates beats a stronger lone one.
        let cal = serde_json::json!({"candidate_min_score": 0.05, "features": ["log_voters"],
                                     "weights": [2.0], "bias": -1.0});
        let mut d = Decoder::new(calibrated_anchors(cal).unwrap());
        let mut p = quiet_preds();
        p[index(0, 5, 3, 2)] = 3.0; // lone, raw 0.95
                                    // A cluster in cell (10, 20): sizes 0, 1, 2 at angle 0, regressed to the same 20×8 box, raw 0.10–0.12.
        for (s, logit) in [(0usize, -2.0f32), (1, -2.1), (2, -2.2)] {
            let k = s * 9;
            p[index(k, 2, 10, 20)] = (20.0 / (20.0 + 10.0 * s as f32)).ln();
            p[index(k, 3, 10, 20)] = (8.0 / (8.0 + 2.0 * s as f32)).ln();
            p[index(k, 5, 10, 20)] = logit;
        }
        let cfg = DecodeConfig::default(); // threshold 0.4: the raw cluster would not pass it
        let dets = d.decode(&p, None, &cfg).unwrap().to_vec();
        let want_lone = sigmoid(-1.0);
        assert_eq!(dets.len(), 1, "{dets:?}");
        let sup3 = sigmoid(2.0 * 3f64.ln() - 1.0);
        assert!((dets[0].score - sup3).abs() < 1e-9, "{dets:?}");
        assert_eq!(dets[0].anchor, 10 * 26 + 20);
        let all = DecodeConfig {
            score_threshold: 0.0,
            ..cfg
        };
        let dets = d.decode(&p, None, &all).unwrap().to_vec();
        assert_eq!(dets.len(), 2, "{dets:?}");
        assert!((dets[1].score - want_lone).abs() < 1e-9);
        assert_eq!(dets[1].anchor, 3 * 26 + 2);
        // Without voting the kept box stays, its support is the same.
        let no_vote = DecodeConfig { vote: false, ..all };
        let plain = d.decode(&p, None, &no_vote).unwrap().to_vec();
        assert_eq!(plain[0].score, dets[0].score);
    }

    #[test]
    fn approx_iou_with_a_calibration_gets_a_caveat_naming_the_file() {
        let cal = serde_json::json!({
            "candidate_min_score": 0.05, "features": ["logit"], "weights": [1.0], "bias": 0.0,
            "fitted_on": "t"
        });
        let calibrated = calibrated_anchors(cal.clone()).unwrap();
        let approx = DecodeConfig {
            iou: IouKind::Approx,
            ..DecodeConfig::default()
        };
        let caveat = calibration_caveat(&calibrated, &approx).expect("a caveat");
        assert!(
            caveat.contains(&calibrated.path.display().to_string()),
            "{caveat}"
        );
        assert_eq!(
            calibration_caveat(&calibrated, &DecodeConfig::default()),
            None
        );
        assert_eq!(calibration_caveat(&test_anchors(), &approx), None);
        // A file with the IoU* fit too needs no caveat.
        let mut v = test_anchors_json();
        v["score_calibration"] = cal.clone();
        v["score_calibration_approx"] = cal;
        let both = Anchors::parse(&v.to_string(), Path::new("both.json")).unwrap();
        assert_eq!(calibration_caveat(&both, &approx), None);
        // An IoU*-only file is not applied with the exact IoU, and says so.
        v.as_object_mut().unwrap().remove("score_calibration");
        let approx_only = Anchors::parse(&v.to_string(), Path::new("ao.json")).unwrap();
        let caveat = calibration_caveat(&approx_only, &DecodeConfig::default()).expect("a caveat");
        assert!(
            caveat.contains("ao.json") && caveat.contains("raw"),
            "{caveat}"
        );
        assert_eq!(calibration_caveat(&approx_only, &approx), None);
    }

    #[test]
    fn each_iou_applies_the_calibration_fitted_with_it() {
        // Exact: score = sigmoid(logit) as raw; approx: sigmoid(logit - 1). A lone box, raw 0.95.
        let mut v = test_anchors_json();
        v["score_calibration"] = serde_json::json!({"candidate_min_score": 0.05,
            "features": ["logit"], "weights": [1.0], "bias": 0.0});
        v["score_calibration_approx"] = serde_json::json!({"candidate_min_score": 0.05,
            "features": ["logit"], "weights": [1.0], "bias": -1.0});
        let mut d = Decoder::new(Anchors::parse(&v.to_string(), Path::new("both.json")).unwrap());
        let mut p = quiet_preds();
        p[index(0, 5, 3, 2)] = 3.0;
        let exact = DecodeConfig::default();
        let approx = DecodeConfig {
            iou: IouKind::Approx,
            ..exact
        };
        let e = d.decode(&p, None, &exact).unwrap().to_vec();
        let a = d.decode(&p, None, &approx).unwrap().to_vec();
        assert_eq!((e.len(), a.len()), (1, 1), "{e:?} {a:?}");
        assert!((e[0].score - sigmoid(3.0)).abs() < 1e-6, "{e:?}");
        assert!((a[0].score - sigmoid(2.0)).abs() < 1e-6, "{a:?}");
        // Without the IoU* block, IoU* falls back to the exact fit.
        v.as_object_mut()
            .unwrap()
            .remove("score_calibration_approx");
        let mut d = Decoder::new(Anchors::parse(&v.to_string(), Path::new("one.json")).unwrap());
        let a = d.decode(&p, None, &approx).unwrap().to_vec();
        assert!((a[0].score - sigmoid(3.0)).abs() < 1e-6, "{a:?}");
    }

    #[test]
    fn a_bad_calibration_block_is_refused_naming_the_field() {
        let cal = serde_json::json!({"candidate_min_score": 0.05, "features": ["log_voters", "logit"],
                                     "weights": [2.0, f64::MAX], "bias": -1.0, "note": "x"});
        let e = calibrated_anchors(cal).unwrap_err().to_string();
        assert!(e.contains("cal-anchors.json") && e.contains("note"), "{e}");
        let cal = serde_json::json!({"candidate_min_score": 0.05, "features": ["log_voters", "area"],
                                     "weights": [2.0, 1.0], "bias": -1.0});
        let e = calibrated_anchors(cal.clone()).unwrap_err().to_string();
        assert!(e.contains("score_calibration.features[1]"), "{e}");
        let mut v = test_anchors_json();
        v["score_calibration_approx"] = cal;
        let e = Anchors::parse(&v.to_string(), Path::new("a.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("score_calibration_approx.features[1]"), "{e}");
    }

    #[test]
    fn theta_wraps_and_short_long_swap() {
        let mut d = Decoder::new(test_anchors());
        let mut p = quiet_preds();
        // Angle anchor 8 (160°) + 0.5 rad wraps past π; v_h large makes h the long side.
        let (k, i, j) = (8, 0, 0);
        p[index(k, 4, i, j)] = 0.5;
        p[index(k, 3, i, j)] = 1.0; // h = 8·e = 21.7 > w = 20
        p[index(k, 5, i, j)] = 5.0;
        let b = d.decode(&p, None, &DecodeConfig::default()).unwrap()[0].obb;
        assert!((b.w - 8.0 * std::f64::consts::E).abs() < 1e-6 && (b.h - 20.0).abs() < 1e-9);
        let raw = (160f64.to_radians() + 0.5).rem_euclid(PI);
        assert!(
            (b.theta_rad - (raw + PI / 2.0).rem_euclid(PI)).abs() < 1e-6,
            "{}",
            b.theta_rad
        );
    }

    #[test]
    fn top_n_threshold_and_shape_errors() {
        let mut d = Decoder::new(test_anchors());
        let mut p = quiet_preds();
        // Far-apart boxes in different cells, scores descending.
        for (n, j) in [0usize, 5, 10, 15, 20].iter().enumerate() {
            p[index(0, 5, 3, *j)] = 4.0 - n as f32;
        }
        let cfg = DecodeConfig {
            top_n: 3,
            ..DecodeConfig::default()
        };
        let dets = d.decode(&p, None, &cfg).unwrap();
        assert_eq!(dets.len(), 3);
        assert!(dets.windows(2).all(|w| w[0].score > w[1].score));
        let cfg = DecodeConfig {
            score_threshold: sigmoid(1.5),
            ..DecodeConfig::default()
        };
        assert_eq!(d.decode(&p, None, &cfg).unwrap().len(), 3); // logits 4, 3, 2
        let e = d.decode(&p[..100], None, &cfg).unwrap_err().to_string();
        assert!(e.contains("100 values") && e.contains("1×486×14×26"), "{e}");
        // NaN logits are skipped, not sorted into the top.
        p[index(1, 5, 0, 0)] = f32::NAN;
        assert_eq!(d.decode(&p, None, &cfg).unwrap().len(), 3);
    }

    fn fine_anchors() -> Anchors {
        let mut a = test_anchors();
        a.fine = Some(FineLevel {
            sizes_px: vec![(10.0, 4.0), (16.0, 6.0)],
            grid_hw: (29, 52),
        });
        a
    }

    fn quiet_fine() -> Vec<f32> {
        let hw = 29 * 52;
        let mut p = vec![0.0f32; 18 * FIELDS * hw];
        for k in 0..18 {
            p[(k * FIELDS + 5) * hw..][..hw].fill(-10.0);
        }
        p
    }

    #[test]
    fn fine_level_anchor_decodes_on_its_own_grid_after_the_coarse_ids() {
        let mut d = Decoder::new(fine_anchors());
        let (coarse, mut fine) = (quiet_preds(), quiet_fine());
        let hw = 29 * 52;
        // Fine size 1 (16×6), angle 2 (40°), cell row 20 col 31.
        let (k, i, j) = (9 + 2, 20, 31);
        for (f, v) in [
            (0, 0.5f32),
            (1, -0.25),
            (2, 0.0),
            (3, 0.0),
            (4, 0.0),
            (5, 2.0),
        ] {
            fine[(k * FIELDS + f) * hw + i * 52 + j] = v;
        }
        let dets = d
            .decode(&coarse, Some(&fine), &DecodeConfig::default())
            .unwrap();
        assert_eq!(dets.len(), 1);
        let b = dets[0].obb;
        assert!(
            (b.cx - (31.5 * 424.0 / 52.0 + 0.5 * 16.0)).abs() < 1e-9,
            "{}",
            b.cx
        );
        assert!(
            (b.cy - (20.5 * 240.0 / 29.0 - 0.25 * 6.0)).abs() < 1e-9,
            "{}",
            b.cy
        );
        assert!((b.w - 16.0).abs() < 1e-9 && (b.h - 6.0).abs() < 1e-9);
        assert!((b.theta_rad - 40f64.to_radians()).abs() < 1e-9);
        assert_eq!(dets[0].anchor, 81 * 14 * 26 + k * hw + i * 52 + j);
    }

    #[test]
    fn both_levels_compete_in_one_top_n_and_one_nms() {
        let mut d = Decoder::new(fine_anchors());
        let (mut coarse, mut fine) = (quiet_preds(), quiet_fine());
        let hw = 29 * 52;
        // A coarse box and a fine box on the same spot (overlapping), and a lone fine box far away.
        // Coarse size 0 (20×8) angle 0 at cell (7, 13).
        coarse[index(0, 5, 7, 13)] = 1.0;
        let (cx, cy) = (13.5 * 424.0 / 26.0, 7.5 * 240.0 / 14.0);
        // Fine size 1 (16×6) at cell (15, 26), its deltas moving it onto the coarse box exactly.
        let (cx8, cy8) = (26.5 * 424.0 / 52.0, 15.5 * 240.0 / 29.0);
        let put = |p: &mut Vec<f32>, k: usize, i: usize, j: usize, f: usize, v: f64| {
            p[(k * FIELDS + f) * hw + i * 52 + j] = v as f32
        };
        put(&mut fine, 9, 15, 26, 0, (cx - cx8) / 16.0);
        put(&mut fine, 9, 15, 26, 1, (cy - cy8) / 6.0);
        put(&mut fine, 9, 15, 26, 2, (20.0f64 / 16.0).ln());
        put(&mut fine, 9, 15, 26, 3, (8.0f64 / 6.0).ln());
        put(&mut fine, 9, 15, 26, 5, 3.0);
        put(&mut fine, 0, 2, 2, 5, 0.5);
        let cfg = DecodeConfig {
            vote: false,
            ..DecodeConfig::default()
        };
        let dets = d.decode(&coarse, Some(&fine), &cfg).unwrap().to_vec();
        // the coarse duplicate (logit 1) is suppressed by the fine box (logit 3)
        assert_eq!(dets.len(), 2, "{dets:?}");
        assert!(dets.iter().all(|x| x.anchor >= 81 * 14 * 26));
        assert!((dets[0].score - sigmoid(3.0)).abs() < 1e-9);
        assert!((dets[1].score - sigmoid(0.5)).abs() < 1e-9);
        let cfg = DecodeConfig { top_n: 1, ..cfg };
        assert_eq!(d.decode(&coarse, Some(&fine), &cfg).unwrap().len(), 1);
    }

    #[test]
    fn a_missing_or_unexpected_fine_output_is_an_error() {
        let mut plain = Decoder::new(test_anchors());
        let mut fine = Decoder::new(fine_anchors());
        let (coarse, f) = (quiet_preds(), quiet_fine());
        let cfg = DecodeConfig::default();
        let e = fine.decode(&coarse, None, &cfg).unwrap_err().to_string();
        assert!(
            e.contains("fine level") && e.contains("no preds_fine"),
            "{e}"
        );
        let e = plain
            .decode(&coarse, Some(&f), &cfg)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no fine level"), "{e}");
        let e = fine
            .decode(&coarse, Some(&f[..7]), &cfg)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("preds_fine has 7 values") && e.contains("1×108×29×52"),
            "{e}"
        );
        assert_eq!(fine_anchors().anchor_count(), 81 * 14 * 26 + 18 * 29 * 52);
    }

    #[test]
    fn fine_level_fields_are_checked() {
        let base = serde_json::json!({
            "sizes_px": (0..9).map(|s| [20.0 + s as f64, 8.0]).collect::<Vec<_>>(),
            "angles_rad": (0..9).map(|a| a as f64 * PI / 9.0).collect::<Vec<_>>(),
            "input": [240, 424], "grid": [14, 26],
            "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]
        });
        let with = |fine: serde_json::Value| {
            let mut v = base.clone();
            v["fine"] = fine;
            Anchors::parse(&v.to_string(), Path::new("a.json"))
        };
        let a = with(serde_json::json!({"sizes_px": [[13.0, 5.0]], "grid": [29, 52]})).unwrap();
        assert_eq!(a.fine.as_ref().unwrap().preds_shape(), [1, 54, 29, 52]);
        for (fine, want) in [
            (
                serde_json::json!({"sizes_px": [], "grid": [29, 52]}),
                "fine.sizes_px has 0",
            ),
            (
                serde_json::json!({"sizes_px": [[4.0, 5.0]], "grid": [29, 52]}),
                "fine.sizes_px[0] = [4, 5]",
            ),
            (
                serde_json::json!({"sizes_px": [[5.0, 4.0]], "grid": [0, 52]}),
                "fine.grid [0, 52]",
            ),
            (
                serde_json::json!({"sizes_px": [[5.0, 4.0]], "grid": [29, 52], "stride": 8}),
                "unknown field",
            ),
        ] {
            let e = with(fine).unwrap_err().to_string();
            assert!(e.contains("a.json") && e.contains(want), "{e}");
        }
        assert!(Anchors::parse(&base.to_string(), Path::new("a.json"))
            .unwrap()
            .fine
            .is_none());
    }

    #[test]
    fn dropping_hopeless_logits_early_keeps_the_result_exact() {
        let mut d = Decoder::new(fine_anchors());
        let (mut coarse, mut fine) = (quiet_preds(), quiet_fine());
        let hw = 29 * 52;
        // Scores on both sides of 0.5 and exactly at logit 0, spread over both levels.
        let mut n = 0;
        for (i, logit) in [-0.2f32, -0.0001, 0.0, 0.0001, 0.7, 2.0, 40.0]
            .iter()
            .enumerate()
        {
            coarse[index(i % 9, 5, i, 2 * i)] = *logit;
            fine[((9 + i) * FIELDS + 5) * hw + 3 * i * 52 + 4 * i] = *logit;
            n += 2 * usize::from(*logit >= 0.0);
        }
        let cfg = DecodeConfig {
            score_threshold: 0.5, // logit 0 sits exactly on it
            vote: false,
            nms_iou: 1.0, // nothing overlaps more than itself: every thresholded box stays
            ..DecodeConfig::default()
        };
        assert_eq!(d.decode(&coarse, Some(&fine), &cfg).unwrap().len(), n);
        for (t, want) in [
            (0.0, 64),
            (1.0, 2),
            (sigmoid(0.7f32 as f64), 6),
            (sigmoid(0.7f32 as f64) + 1e-12, 4),
        ] {
            let cfg = DecodeConfig {
                score_threshold: t,
                ..cfg
            };
            let got = d.decode(&coarse, Some(&fine), &cfg).unwrap().len();
            assert_eq!(got, want, "threshold {t}");
        }
        assert_eq!(min_logit_for(-1.0), f32::NEG_INFINITY);
        assert!((min_logit_for(0.5) + 1e-3).abs() < 1e-6);
    }

    #[test]
    fn anchors_file_errors_name_the_field() {
        let bad = r#"{"sizes_px": [[1,2]], "angles_rad": [], "input": [240,424], "grid": [14,26], "mean": [0,0,0], "std": [1,1,1]}"#;
        let e = Anchors::parse(bad, Path::new("a.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("a.json") && e.contains("sizes_px has 1"), "{e}");
        let e = Anchors::parse("{", Path::new("a.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("invalid json"), "{e}");
        assert_eq!(safe_exp(2.0), 2.0 * std::f64::consts::E);
        assert_eq!(safe_exp(0.0), 1.0);
    }
}
