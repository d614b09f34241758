//! Score calibration after NMS (anchors.json `score_calibration`, docs/CONTRACTS.md "Detector
//! model"): a kept box's score becomes a logistic model's probability that it is a true positive at
//! IoU 0.5, from its raw confidence, its size and the candidates that back it.
//!
//! Why: the network's confidence is trained toward the IoU a positive reaches, so a small bottle,
//! whose boxes rarely overlap well, scores like a look-alike stick; and a bottle lights up many
//! neighbouring anchors where a distractor lights up few, which NMS throws away. Fitted on the
//! validation split by `training/calibrate.py` (the reference is
//! `training/aerograsp_train/calibrate.py`, whose feature names and clamps these are); the measured
//! gain is in training/README.md, "Session 10".
//!
//! A model without the block keeps its raw scores; the decoder then behaves as before.

use serde::Deserialize;

use super::decode::sigmoid;
use super::obb::Obb;

/// Raw scores are clamped into [ε, 1 − ε] before their logit, as the Python fit does.
const SCORE_CLAMP: f64 = 1e-7;
/// Sides below this are clamped before their log.
const MIN_SIDE_PX: f64 = 0.5;

/// What backs a kept box: the candidates overlapping it by more than the NMS IoU (itself included),
/// box voting's voters, whether or not voting is on.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Support {
    pub voters: usize,
    pub score_sum: f64,
}

/// The calibration's inputs, by the names anchors.json uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feature {
    Logit,
    LogLongPx,
    LogShortPx,
    LogLongPxSq,
    LogVoters,
    LogVoterScoreSum,
}

impl Feature {
    pub const ALL: [Feature; 6] = [
        Feature::Logit,
        Feature::LogLongPx,
        Feature::LogShortPx,
        Feature::LogLongPxSq,
        Feature::LogVoters,
        Feature::LogVoterScoreSum,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Feature::Logit => "logit",
            Feature::LogLongPx => "log_long_px",
            Feature::LogShortPx => "log_short_px",
            Feature::LogLongPxSq => "log_long_px_sq",
            Feature::LogVoters => "log_voters",
            Feature::LogVoterScoreSum => "log_voter_score_sum",
        }
    }

    fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name)
    }

    /// `obb` is the kept (voted, normalized) box, `raw_score` the network's sigmoid.
    pub fn value(self, obb: &Obb, raw_score: f64, support: Support) -> f64 {
        let long_px = obb.w.max(obb.h).max(MIN_SIDE_PX);
        let short_px = obb.w.min(obb.h).max(MIN_SIDE_PX);
        match self {
            Feature::Logit => {
                let s = raw_score.clamp(SCORE_CLAMP, 1.0 - SCORE_CLAMP);
                (s / (1.0 - s)).ln()
            }
            Feature::LogLongPx => long_px.ln(),
            Feature::LogShortPx => short_px.ln(),
            Feature::LogLongPxSq => long_px.ln().powi(2),
            Feature::LogVoters => (support.voters.max(1) as f64).ln(),
            Feature::LogVoterScoreSum => support.score_sum.max(SCORE_CLAMP).ln(),
        }
    }
}

/// The block as it is written in anchors.json.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct CalibrationFile {
    candidate_min_score: f64,
    features: Vec<String>,
    weights: Vec<f64>,
    bias: f64,
    /// Where it was fitted (split, counts); for people, not used.
    #[serde(default)]
    #[allow(dead_code)]
    fitted_on: Option<String>,
}

/// A checked calibration: weights by feature, and the raw score candidates are taken from.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreCalibration {
    /// Candidates enter NMS from this raw score up, whatever the final threshold: the voter counts
    /// were fitted on that candidate set.
    pub candidate_min_score: f64,
    terms: Vec<(Feature, f64)>,
    bias: f64,
}

impl ScoreCalibration {
    /// Checks the block; the error names the field, prefixed by the block's key in anchors.json
    /// (`block`: `score_calibration` or `score_calibration_approx`).
    pub(super) fn from_file(f: &CalibrationFile, block: &str) -> Result<Self, String> {
        let at = |field: &str, msg: String| format!("{block}.{field}: {msg}");
        if !(f.candidate_min_score.is_finite() && (0.0..1.0).contains(&f.candidate_min_score)) {
            return Err(at(
                "candidate_min_score",
                format!("want a number in [0, 1), got {}", f.candidate_min_score),
            ));
        }
        if f.features.is_empty() {
            return Err(at("features", "want at least one name".into()));
        }
        if f.weights.len() != f.features.len() {
            return Err(at(
                "weights",
                format!(
                    "{} numbers for {} features, want one per feature",
                    f.weights.len(),
                    f.features.len()
                ),
            ));
        }
        let mut terms = Vec::with_capacity(f.features.len());
        for (n, (name, &w)) in f.features.iter().zip(&f.weights).enumerate() {
            let feature = Feature::from_name(name).ok_or_else(|| {
                let known: Vec<&str> = Feature::ALL.iter().map(|f| f.name()).collect();
                at(
                    &format!("features[{n}]"),
                    format!("{name:?} is not one of {}", known.join(", ")),
                )
            })?;
            if terms.iter().any(|&(f, _)| f == feature) {
                return Err(at(
                    &format!("features[{n}]"),
                    format!("{name:?} is listed twice"),
                ));
            }
            if !w.is_finite() {
                return Err(at(&format!("weights[{n}]"), format!("{w} is not finite")));
            }
            terms.push((feature, w));
        }
        if !f.bias.is_finite() {
            return Err(at("bias", format!("{} is not finite", f.bias)));
        }
        Ok(Self {
            candidate_min_score: f.candidate_min_score,
            terms,
            bias: f.bias,
        })
    }

    /// The calibrated score of a kept box, in (0, 1).
    pub fn score(&self, obb: &Obb, raw_score: f64, support: Support) -> f64 {
        sigmoid(
            self.bias
                + (self.terms.iter())
                    .map(|&(f, w)| w * f.value(obb, raw_score, support))
                    .sum::<f64>(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(v: serde_json::Value) -> Result<ScoreCalibration, String> {
        let f: CalibrationFile = serde_json::from_value(v).map_err(|e| e.to_string())?;
        ScoreCalibration::from_file(&f, "score_calibration")
    }

    fn block(features: &[&str], weights: &[f64]) -> serde_json::Value {
        serde_json::json!({"candidate_min_score": 0.05, "features": features, "weights": weights,
                           "bias": -1.0, "fitted_on": "a test"})
    }

    #[test]
    fn the_score_is_the_logistic_of_the_weighted_features() {
        let cal = parse(block(
            &["logit", "log_long_px", "log_voters", "log_voter_score_sum"],
            &[2.0, 0.5, 1.0, -0.25],
        ))
        .unwrap();
        let obb = Obb::new(10.0, 20.0, 40.0, 10.0, 0.3);
        let sup = Support {
            voters: 4,
            score_sum: 2.5,
        };
        let z =
            -1.0 + 2.0 * (0.8f64 / 0.2).ln() + 0.5 * 40f64.ln() + 4f64.ln() - 0.25 * 2.5f64.ln();
        let want = 1.0 / (1.0 + (-z).exp());
        assert!((cal.score(&obb, 0.8, sup) - want).abs() < 1e-12);
    }

    #[test]
    fn sides_are_read_long_then_short_and_clamped() {
        let (a, b) = (
            Obb::new(0.0, 0.0, 40.0, 10.0, 0.0),
            Obb::new(0.0, 0.0, 10.0, 40.0, 0.0),
        );
        let s = Support::default();
        for f in [
            Feature::LogLongPx,
            Feature::LogShortPx,
            Feature::LogLongPxSq,
        ] {
            assert_eq!(f.value(&a, 0.5, s), f.value(&b, 0.5, s));
        }
        let tiny = Obb::new(0.0, 0.0, 0.0, 0.0, 0.0);
        assert_eq!(Feature::LogShortPx.value(&tiny, 0.5, s), MIN_SIDE_PX.ln());
        // No voters and a zero sum are clamped, not -inf; saturated scores stay finite.
        assert_eq!(Feature::LogVoters.value(&tiny, 0.5, s), 0.0);
        assert!(Feature::LogVoterScoreSum.value(&tiny, 0.5, s).is_finite());
        assert!(Feature::Logit.value(&tiny, 1.0, s).is_finite());
        assert!(Feature::Logit.value(&tiny, 0.0, s).is_finite());
    }

    #[test]
    fn extreme_weights_give_scores_in_the_unit_interval() {
        let cal = parse(block(&["logit"], &[1e6])).unwrap();
        let obb = Obb::new(0.0, 0.0, 20.0, 5.0, 0.0);
        assert_eq!(cal.score(&obb, 0.99, Support::default()), 1.0);
        assert_eq!(cal.score(&obb, 0.01, Support::default()), 0.0);
    }

    #[test]
    fn bad_blocks_name_the_field() {
        let cases = [
            (block(&["logit", "size"], &[1.0, 2.0]), "features[1]"),
            (block(&["logit", "logit"], &[1.0, 2.0]), "features[1]"),
            (
                block(&["logit", "log_voters"], &[1.0]),
                "score_calibration.weights",
            ),
            (block(&[], &[]), "score_calibration.features"),
            (
                serde_json::json!({"candidate_min_score": 1.5, "features": ["logit"], "weights": [1.0], "bias": 0.0}),
                "candidate_min_score",
            ),
            (
                serde_json::json!({"candidate_min_score": 0.05, "features": ["logit"], "weights": [1.0], "bias": 0.0, "extra": 1}),
                "unknown field `extra`",
            ),
            (
                serde_json::json!({"candidate_min_score": 0.05, "features": ["logit"], "weights": [1.0]}),
                "missing field `bias`",
            ),
        ];
        for (v, want) in cases {
            let e = parse(v.clone()).unwrap_err();
            assert!(e.contains(want), "{v}: {e}");
        }
    }
}
