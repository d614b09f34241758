//! VIO delay by velocity cross-correlation (the paper's method).
//!
//! The VIO's own velocity is used when it sends one (ODOMETRY carries it; VINS-mono estimates it
//! and its noise is a fraction of differentiated positions': at 10 Hz, 1 cm of position noise is
//! 7 cm/s of velocity noise); otherwise the VIO positions are differentiated into velocity
//! (central differences, which add no lag). Both the VIO velocity and the autopilot's own velocity estimate are resampled on one uniform
//! grid over their common span, and the normalised cross-correlation over the three axes is
//! searched for its peak over candidate lags. The peak is refined below the grid step by a
//! parabola through it and its neighbours. The lag is how much later the VIO shows a motion than
//! the autopilot does, i.e. what EKF2_EV_DELAY must cover when both are stamped on arrival.
//!
//! Only flights count: the daemon keeps samples from arming to disarming
//! ([`DelayEstimator::set_recording`]), so EKF2's start-up swing never enters the window.
//!
//! Time is passed in (seconds on any one monotonic clock); nothing here reads a clock.
//!
//! The lag is found on our clock but EKF2 reads EKF2_EV_DELAY on the autopilot's, so it is
//! scaled by the autopilot's clock rate against ours, measured from its stamps on the reference
//! stream. On hardware both run at real time (the rate is 1 to a few ppm); PX4 in lockstep SITL
//! runs at the simulator's pace, and at 0.69x real time a 140 ms lag of simulated time arrives
//! as ~200 ms of ours (measured on this 2-core VM under steal: the unscaled estimate was 211 ms).

use std::collections::VecDeque;

use nalgebra::Vector3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DelayEstimatorConfig {
    /// Sliding window kept and correlated, s.
    pub window_s: f64,
    /// Step of the searched lags, s (the peak is refined below it by a parabola).
    pub grid_dt_s: f64,
    /// Lags searched: [min_lag_s, max_lag_s].
    pub min_lag_s: f64,
    pub max_lag_s: f64,
    /// Below this reference-velocity variance (summed over axes, m²/s²) the vehicle is "still".
    pub min_velocity_variance: f64,
    /// A peak correlation below this is no estimate.
    pub min_confidence: f64,
    /// The common span must be at least this long, s.
    pub min_span_s: f64,
}

impl Default for DelayEstimatorConfig {
    fn default() -> Self {
        Self {
            // A hover mission's motion is its take-off and its landing, 25-35 s apart: the
            // window holds both (measured against real PX4 SITL: with 15 s the estimate at the
            // end of a 20 s hover saw only the landing and scattered by +-40 ms).
            window_s: 40.0,
            grid_dt_s: 0.002,
            min_lag_s: -0.1,
            max_lag_s: 0.4,
            min_velocity_variance: 0.01,
            min_confidence: 0.5,
            min_span_s: 4.0,
        }
    }
}

/// A delay estimate.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DelayEstimate {
    /// VIO lag behind the autopilot's velocity, ms (positive = VIO later).
    pub lag_ms: f64,
    /// The normalised cross-correlation at the peak, in [0, 1].
    pub confidence: f64,
    /// Grid samples that went into the correlation.
    pub samples: usize,
    /// The autopilot's clock against ours over the window (1.0 where it sent no stamps);
    /// `lag_ms` is already on the autopilot's clock.
    pub autopilot_clock_rate: f64,
}

/// Fewer stamp pairs than this, or a shorter span than the estimator's `min_span_s`, and the
/// rate is taken as 1.
const MIN_CLOCK_PAIRS: usize = 10;
/// A rate outside this is a broken stamp, not a clock.
const CLOCK_RATE_RANGE: (f64, f64) = (0.05, 20.0);

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DelayError {
    #[error("delay estimate: not enough data ({span_s:.1} s of overlap, need {need_s:.1} s)")]
    NotEnoughData { span_s: f64, need_s: f64 },
    #[error(
        "delay estimate: not enough motion (velocity variance {variance:.4} m²/s², need {need:.4})"
    )]
    NotEnoughMotion { variance: f64, need: f64 },
    #[error("delay estimate: VIO and autopilot velocity do not correlate (peak {peak:.2}, need {need:.2})")]
    Uncorrelated { peak: f64, need: f64 },
    #[error("delay estimate: peak at the edge of the searched lags ({lag_ms:.0} ms); the true lag is outside [{min_ms:.0}, {max_ms:.0}] ms")]
    OutOfRange {
        lag_ms: f64,
        min_ms: f64,
        max_ms: f64,
    },
}

/// The sans-IO delay estimator.
#[derive(Debug, Clone)]
pub struct DelayEstimator {
    cfg: DelayEstimatorConfig,
    vio: VecDeque<(f64, Vector3<f64>)>,
    /// The VIO's own velocity (NED), when it sends one.
    vio_vel: VecDeque<(f64, Vector3<f64>)>,
    reference: VecDeque<(f64, Vector3<f64>)>,
    /// (our time, the autopilot's time) of each reference sample, s.
    clock: VecDeque<(f64, f64)>,
    /// Whether samples are kept (see [`DelayEstimator::set_recording`]).
    recording: bool,
}

fn trim(q: &mut VecDeque<(f64, Vector3<f64>)>, keep_from: f64) {
    while q.front().is_some_and(|(t, _)| *t < keep_from) {
        q.pop_front();
    }
}

fn push(q: &mut VecDeque<(f64, Vector3<f64>)>, t_s: f64, v: Vector3<f64>) -> bool {
    if !t_s.is_finite() || !v.iter().all(|x| x.is_finite()) {
        return false;
    }
    if q.back().is_some_and(|(last, _)| t_s <= *last) {
        return false;
    }
    q.push_back((t_s, v));
    true
}

/// Linear interpolation of a time-sorted series at `t` (within its span).
fn interp(series: &[(f64, Vector3<f64>)], t: f64, hint: &mut usize) -> Option<Vector3<f64>> {
    if series.len() < 2 || t < series[0].0 || t > series[series.len() - 1].0 {
        return None;
    }
    while *hint + 1 < series.len() && series[*hint + 1].0 < t {
        *hint += 1;
    }
    let (t0, a) = series[*hint];
    let (t1, b) = series[(*hint + 1).min(series.len() - 1)];
    if t1 <= t0 {
        return Some(a);
    }
    let w = (t - t0) / (t1 - t0);
    Some(a + (b - a) * w)
}

impl DelayEstimator {
    pub fn new(cfg: DelayEstimatorConfig) -> Self {
        Self {
            cfg,
            vio: VecDeque::new(),
            vio_vel: VecDeque::new(),
            reference: VecDeque::new(),
            clock: VecDeque::new(),
            recording: true,
        }
    }

    /// Keep samples only while `on` (the daemon: while the vehicle is armed); switching on
    /// forgets what came before. EKF2's estimate at its start swings by up to 1.6 m/s with
    /// nothing moving (measured in PX4 SITL's ULog, the first 2 s after boot), and a swing at
    /// the edge of the window biases every lag that shifts it out: with PX4's boot in the 40 s
    /// window, hover flights estimated 12-83 ms for a 140 ms lag.
    pub fn set_recording(&mut self, on: bool) {
        if on && !self.recording {
            self.clear();
        }
        self.recording = on;
    }

    pub fn is_recording(&self) -> bool {
        self.recording
    }

    pub fn config(&self) -> &DelayEstimatorConfig {
        &self.cfg
    }

    /// A VIO position (NED, m) at its arrival time. Out-of-order or non-finite samples are dropped.
    pub fn push_vio_position(&mut self, t_s: f64, p_ned: Vector3<f64>) {
        if !self.recording {
            return;
        }
        if push(&mut self.vio, t_s, p_ned) {
            // Keep the lag margin too, so the whole window can be shifted by max_lag.
            trim(
                &mut self.vio,
                t_s - self.cfg.window_s - self.cfg.max_lag_s.abs() - 1.0,
            );
        }
    }

    /// The VIO's own velocity (NED, m/s) at the arrival time of its sample; once the VIO sends
    /// velocities they are used instead of differentiated positions.
    pub fn push_vio_velocity(&mut self, t_s: f64, v_ned: Vector3<f64>) {
        if !self.recording {
            return;
        }
        if push(&mut self.vio_vel, t_s, v_ned) {
            trim(
                &mut self.vio_vel,
                t_s - self.cfg.window_s - self.cfg.max_lag_s.abs() - 1.0,
            );
        }
    }

    /// The autopilot's velocity (NED, m/s) at its arrival time.
    pub fn push_reference_velocity(&mut self, t_s: f64, v_ned: Vector3<f64>) {
        if !self.recording {
            return;
        }
        if push(&mut self.reference, t_s, v_ned) {
            trim(
                &mut self.reference,
                t_s - self.cfg.window_s - self.cfg.max_lag_s.abs() - 1.0,
            );
        }
    }

    /// The autopilot's own stamp (s, its clock) of a reference sample that reached us at `our_s`.
    /// A stamp that goes backwards (the autopilot rebooted) starts the pairs afresh.
    pub fn push_autopilot_clock(&mut self, our_s: f64, autopilot_s: f64) {
        if !self.recording {
            return;
        }
        if !our_s.is_finite() || !autopilot_s.is_finite() {
            return;
        }
        match self.clock.back() {
            Some(&(o, a)) if autopilot_s < a || our_s < o => self.clock.clear(),
            Some(&(o, _)) if our_s == o => return,
            _ => {}
        }
        self.clock.push_back((our_s, autopilot_s));
        let keep_from = our_s - self.cfg.window_s - self.cfg.max_lag_s.abs() - 1.0;
        while self.clock.front().is_some_and(|(o, _)| *o < keep_from) {
            self.clock.pop_front();
        }
    }

    /// d(autopilot time)/d(our time): the least-squares slope of the stamp pairs.
    pub fn autopilot_clock_rate(&self) -> f64 {
        let n = self.clock.len();
        let (Some(first), Some(last)) = (self.clock.front(), self.clock.back()) else {
            return 1.0;
        };
        if n < MIN_CLOCK_PAIRS || last.0 - first.0 < self.cfg.min_span_s {
            return 1.0;
        }
        // centred on the first pair, so the sums stay small whatever the clocks read
        let (o0, a0) = *first;
        let (mut so, mut sa) = (0.0, 0.0);
        for (o, a) in &self.clock {
            so += o - o0;
            sa += a - a0;
        }
        let (mo, ma) = (so / n as f64, sa / n as f64);
        let (mut soa, mut soo) = (0.0, 0.0);
        for (o, a) in &self.clock {
            let (d_o, d_a) = (o - o0 - mo, a - a0 - ma);
            soa += d_o * d_a;
            soo += d_o * d_o;
        }
        let rate = soa / soo;
        if rate.is_finite() && rate > CLOCK_RATE_RANGE.0 && rate < CLOCK_RATE_RANGE.1 {
            rate
        } else {
            1.0
        }
    }

    /// Forgets everything (after a VIO reset, the positions jump).
    pub fn clear(&mut self) {
        self.vio.clear();
        self.vio_vel.clear();
        self.reference.clear();
        self.clock.clear();
    }

    /// The VIO's velocity: its own, else central differences of its positions.
    fn vio_velocity(&self) -> Vec<(f64, Vector3<f64>)> {
        if self.vio_vel.len() >= 3 {
            return self.vio_vel.iter().copied().collect();
        }
        let p: Vec<_> = self.vio.iter().copied().collect();
        (1..p.len().saturating_sub(1))
            .filter_map(|i| {
                let dt = p[i + 1].0 - p[i - 1].0;
                (dt > 0.0).then(|| (p[i].0, (p[i + 1].1 - p[i - 1].1) / dt))
            })
            .collect()
    }

    pub fn estimate(&self) -> Result<DelayEstimate, DelayError> {
        let c = &self.cfg;
        let vio_v = self.vio_velocity();
        let reference: Vec<_> = self.reference.iter().copied().collect();
        let span = |s: &[(f64, Vector3<f64>)]| s.first().zip(s.last()).map(|(a, b)| (a.0, b.0));
        let (Some((v0, v1)), Some((r0, r1))) = (span(&vio_v), span(&reference)) else {
            return Err(DelayError::NotEnoughData {
                span_s: 0.0,
                need_s: c.min_span_s,
            });
        };
        // The VIO window: the newest window_s of VIO velocity whose lag-shifted reference exists.
        let end = v1.min(r1 + c.min_lag_s.min(0.0));
        let start = v0.max(r0 + c.max_lag_s).max(end - c.window_s);
        let span_s = end - start;
        if span_s < c.min_span_s {
            return Err(DelayError::NotEnoughData {
                span_s: span_s.max(0.0),
                need_s: c.min_span_s,
            });
        }
        // Correlated at the VIO's own sample times: interpolating a 10 Hz series onto a fine
        // grid bends its edges (chords under a concave rise) and biased the lag by ~+6 ms; the
        // 30 Hz reference is interpolated instead, where that error is 9x smaller.
        let samples: Vec<(f64, Vector3<f64>)> = vio_v
            .iter()
            .copied()
            .filter(|(t, _)| *t >= start && *t <= end)
            .collect();
        let n = samples.len();
        let a: Vec<Vector3<f64>> = samples.iter().map(|(_, v)| *v).collect();
        if n < 3 {
            return Err(DelayError::NotEnoughData {
                span_s,
                need_s: c.min_span_s,
            });
        }
        // Motion check on the reference over the same span.
        let mut hint = 0;
        let ref_span: Vec<Vector3<f64>> = samples
            .iter()
            .filter_map(|(t, _)| interp(&reference, *t, &mut hint))
            .collect();
        let variance = total_variance(&ref_span);
        if variance < c.min_velocity_variance {
            return Err(DelayError::NotEnoughMotion {
                variance,
                need: c.min_velocity_variance,
            });
        }
        // Only the axes that moved: in a hover mission x and y carry centimetres of drift whose
        // shape in EKF2's estimate is its own fusion error, not the VIO's timing; pooled in,
        // they pulled the lag 3 ms off on real PX4 SITL data (and far more on their own).
        let axis_var = axis_variances(&ref_span);
        let max_var = axis_var.iter().cloned().fold(0.0, f64::max);
        let axes: Vec<usize> = (0..3).filter(|&i| axis_var[i] >= 0.1 * max_var).collect();
        let k_min = (c.min_lag_s / c.grid_dt_s).round() as i64;
        let k_max = (c.max_lag_s / c.grid_dt_s).round() as i64;
        let mut scores = Vec::with_capacity((k_max - k_min + 1) as usize);
        for k in k_min..=k_max {
            let lag = k as f64 * c.grid_dt_s;
            let mut hint = 0;
            let b: Vec<Vector3<f64>> = samples
                .iter()
                .filter_map(|(t, _)| interp(&reference, *t - lag, &mut hint))
                .collect();
            scores.push(if b.len() == n {
                normalized_correlation(&a, &b, &axes)
            } else {
                f64::NAN
            });
        }
        let (best, peak) = scores
            .iter()
            .enumerate()
            .filter(|(_, s)| s.is_finite())
            .max_by(|x, y| x.1.total_cmp(y.1))
            .map(|(i, s)| (i, *s))
            .ok_or(DelayError::NotEnoughData {
                span_s,
                need_s: c.min_span_s,
            })?;
        let lag_at = |i: f64| (k_min as f64 + i) * c.grid_dt_s * 1000.0;
        if peak < c.min_confidence {
            return Err(DelayError::Uncorrelated {
                peak,
                need: c.min_confidence,
            });
        }
        if best == 0 || best + 1 == scores.len() {
            return Err(DelayError::OutOfRange {
                lag_ms: lag_at(best as f64),
                min_ms: c.min_lag_s * 1000.0,
                max_ms: c.max_lag_s * 1000.0,
            });
        }
        let (l, m, r) = (scores[best - 1], scores[best], scores[best + 1]);
        let denom = l - 2.0 * m + r;
        let delta = if denom.abs() > 1e-12 {
            (0.5 * (l - r) / denom).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        let rate = self.autopilot_clock_rate();
        Ok(DelayEstimate {
            lag_ms: lag_at(best as f64 + delta) * rate,
            confidence: peak.clamp(0.0, 1.0),
            samples: n,
            autopilot_clock_rate: rate,
        })
    }
}

fn mean(v: &[Vector3<f64>]) -> Vector3<f64> {
    v.iter().fold(Vector3::zeros(), |s, x| s + x) / v.len().max(1) as f64
}

fn total_variance(v: &[Vector3<f64>]) -> f64 {
    let m = mean(v);
    v.iter().map(|x| (x - m).norm_squared()).sum::<f64>() / v.len().max(1) as f64
}

fn axis_variances(v: &[Vector3<f64>]) -> [f64; 3] {
    let m = mean(v);
    let mut out = [0.0; 3];
    for x in v {
        for (i, o) in out.iter_mut().enumerate() {
            *o += (x[i] - m[i]).powi(2);
        }
    }
    out.map(|s| s / v.len().max(1) as f64)
}

/// Pearson correlation with the given axes pooled (each axis centred on its own mean).
fn normalized_correlation(a: &[Vector3<f64>], b: &[Vector3<f64>], axes: &[usize]) -> f64 {
    let (ma, mb) = (mean(a), mean(b));
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (dx, dy) = (x - ma, y - mb);
        for &i in axes {
            ab += dx[i] * dy[i];
            aa += dx[i] * dx[i];
            bb += dy[i] * dy[i];
        }
    }
    if aa <= 0.0 || bb <= 0.0 {
        return 0.0;
    }
    ab / (aa * bb).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A vehicle flying a smooth, non-periodic-looking pattern: velocity and its integral.
    fn velocity(t: f64) -> Vector3<f64> {
        Vector3::new(
            0.6 * (0.9 * t).sin() + 0.3 * (2.3 * t + 0.4).sin(),
            0.5 * (0.5 * t + 1.0).cos() + 0.2 * (3.1 * t).sin(),
            0.2 * (1.3 * t + 0.2).sin(),
        )
    }
    fn position(t: f64) -> Vector3<f64> {
        Vector3::new(
            -0.6 / 0.9 * (0.9 * t).cos() - 0.3 / 2.3 * (2.3 * t + 0.4).cos(),
            (0.5 * t + 1.0).sin() - 0.2 / 3.1 * (3.1 * t).cos(),
            -0.2 / 1.3 * (1.3 * t + 0.2).cos(),
        )
    }

    /// VIO at `vio_hz` arriving `lag_s` late, autopilot velocity at 30 Hz, small noise.
    fn run(lag_s: f64, vio_hz: f64, seconds: f64) -> Result<DelayEstimate, DelayError> {
        let mut est = DelayEstimator::new(DelayEstimatorConfig::default());
        let mut seed = 12345u64;
        let mut noise = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.004
        };
        let steps = (seconds * 300.0) as usize;
        let (vio_every, ref_every) = ((300.0 / vio_hz) as usize, 10);
        for k in 0..steps {
            let t = 100.0 + k as f64 / 300.0;
            if k % ref_every == 0 {
                est.push_reference_velocity(t, velocity(t));
            }
            if k % vio_every == 0 {
                let p = position(t - lag_s) + Vector3::new(noise(), noise(), noise());
                est.push_vio_position(t, p);
            }
        }
        est.estimate()
    }

    #[test]
    fn recovers_known_lags() {
        for lag_ms in [60.0, 140.0, 200.0] {
            let e = run(lag_ms / 1000.0, 30.0, 20.0).unwrap();
            assert!((e.lag_ms - lag_ms).abs() < 5.0, "lag {lag_ms}: got {e:?}");
            assert!(e.confidence > 0.9, "{e:?}");
        }
    }

    /// A lockstep autopilot at 0.69x real time (as PX4 SITL ran on this VM under steal): the
    /// vehicle and the VIO's 140 ms latency live on its clock, we see both stretched. The lag is
    /// reported on the autopilot's clock, which EKF2_EV_DELAY is read on; unscaled it was ~203 ms.
    #[test]
    fn the_lag_is_on_the_autopilot_clock_when_it_runs_slow() {
        let rate = 0.69;
        let lag_sim_s = 0.14;
        let mut est = DelayEstimator::new(DelayEstimatorConfig::default());
        let steps = (30.0 * 300.0) as usize;
        for k in 0..steps {
            let ours = 100.0 + k as f64 / 300.0;
            let sim = 50.0 + (ours - 100.0) * rate;
            if k % 10 == 0 {
                est.push_reference_velocity(ours, velocity(sim) * rate);
                // stamps in whole ms, as LOCAL_POSITION_NED's time_boot_ms
                est.push_autopilot_clock(ours, (sim * 1000.0).floor() / 1000.0);
            }
            if k % 30 == 0 {
                est.push_vio_position(ours, position(sim - lag_sim_s));
            }
        }
        let e = est.estimate().unwrap();
        assert!((e.autopilot_clock_rate - rate).abs() < 1e-3, "{e:?}");
        assert!((e.lag_ms - 140.0).abs() < 5.0, "{e:?}");
    }

    #[test]
    fn a_rebooted_autopilot_clock_starts_the_rate_afresh() {
        let mut est = DelayEstimator::new(DelayEstimatorConfig::default());
        for k in 0..100 {
            est.push_autopilot_clock(k as f64 * 0.1, 500.0 + k as f64 * 0.05);
        }
        assert!((est.autopilot_clock_rate() - 0.5).abs() < 1e-9);
        for k in 100..120 {
            est.push_autopilot_clock(k as f64 * 0.1, (k - 100) as f64 * 0.1);
        }
        assert_eq!(
            est.autopilot_clock_rate(),
            1.0,
            "2 s of pairs since the reboot: too short"
        );
    }

    #[test]
    fn recovers_lag_from_10hz_vio() {
        // The SITL's VIO stand-in: 10 Hz, ~140 ms.
        let e = run(0.14, 10.0, 20.0).unwrap();
        assert!((e.lag_ms - 140.0).abs() < 5.0, "{e:?}");
    }

    /// The hover mission's motion (what real PX4 SITL flies): on the ground, a 0.7 m/s climb of
    /// 1.5 m, a still hover, a 0.5 m/s descent; VIO at 10 Hz with 1 cm / 2 cm/s noise.
    fn hover_profile_vz(t: f64) -> f64 {
        let edge = |t0: f64, t1: f64, v: f64| {
            // first-order response (0.25 s) of PX4's velocity loop to a step on and off
            let on = if t > t0 {
                1.0 - (-(t - t0) / 0.25).exp()
            } else {
                0.0
            };
            let off = if t > t1 {
                1.0 - (-(t - t1) / 0.25).exp()
            } else {
                0.0
            };
            v * (on - off)
        };
        edge(3.0, 5.14, -0.7) + edge(28.0, 31.0, 0.5)
    }

    fn run_hover_profile(lag_s: f64, with_velocity: bool) -> Result<DelayEstimate, DelayError> {
        run_flight(lag_s, with_velocity, false, false)
    }

    /// The hover profile; `boot_transient`: the history starts at the autopilot's boot, where
    /// EKF2's vertical velocity swings (to -1.6 m/s, decaying in 0.3 s, as PX4 SITL's ULog shows)
    /// with nothing moving; `gate`: recording starts at arming, 2.5 s (the daemon's use).
    fn run_flight(
        lag_s: f64,
        with_velocity: bool,
        boot_transient: bool,
        gate: bool,
    ) -> Result<DelayEstimate, DelayError> {
        let mut est = DelayEstimator::new(DelayEstimatorConfig::default());
        if gate {
            est.set_recording(false);
        }
        let mut seed = 99u64;
        let mut noise = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            // uniform in [-0.5, 0.5) * sqrt(12) = unit variance
            ((seed >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 12f64.sqrt()
        };
        let dt = 1.0 / 300.0;
        let lag_steps = (lag_s / dt).round() as usize;
        let mut z_hist: Vec<f64> = Vec::new();
        let mut z = 0.0;
        for k in 0..(34.0 / dt) as usize {
            let t = k as f64 * dt;
            z += hover_profile_vz(t) * dt;
            z_hist.push(z);
            if gate && t >= 2.5 && !est.is_recording() {
                est.set_recording(true);
            }
            if k % 10 == 0 {
                let swing = if boot_transient && t < 2.0 {
                    -1.6 * (-t / 0.3).exp()
                } else {
                    0.0
                };
                let v = Vector3::new(0.0, 0.0, hover_profile_vz(t) + swing);
                est.push_reference_velocity(t, v);
            }
            if k % 30 == 0 && k >= lag_steps {
                // captured lag_s ago, arriving now
                let tc = t - lag_steps as f64 * dt;
                let zc = z_hist[k - lag_steps];
                let p = Vector3::new(0.01 * noise(), 0.01 * noise(), zc + 0.01 * noise());
                est.push_vio_position(t, p);
                if with_velocity {
                    let vz = hover_profile_vz(tc) + 0.02 * noise();
                    let v = Vector3::new(0.02 * noise(), 0.02 * noise(), vz);
                    est.push_vio_velocity(t, v);
                }
            }
        }
        est.estimate()
    }

    #[test]
    fn recovers_the_lag_of_a_hover_mission_within_10_ms() {
        for lag_ms in [80.0, 140.0, 200.0] {
            let e = run_hover_profile(lag_ms / 1000.0, true).unwrap();
            assert!((e.lag_ms - lag_ms).abs() < 10.0, "lag {lag_ms}: got {e:?}");
            // differentiated positions alone: noisier, reported for comparison
            let d = run_hover_profile(lag_ms / 1000.0, false);
            eprintln!(
                "lag {lag_ms}: with VIO velocity {:.1} ms, differentiated {:?}",
                e.lag_ms,
                d.map(|d| d.lag_ms)
            );
        }
    }

    /// Before: the daemon kept samples from the autopilot's boot on, and EKF2's start-up swing
    /// at the window's edge pulled the lag to the low edge of the search.
    #[test]
    fn the_autopilots_boot_is_not_in_the_estimate_once_it_records_from_arming() {
        let ungated = run_flight(0.14, true, true, false);
        eprintln!("recording from the boot on: {ungated:?}");
        assert!(
            ungated
                .as_ref()
                .map_or(true, |e| (e.lag_ms - 140.0).abs() > 20.0),
            "the swing should bias an ungated estimate: {ungated:?}"
        );
        for lag_ms in [80.0, 140.0, 200.0] {
            let e = run_flight(lag_ms / 1000.0, true, true, true).unwrap();
            assert!((e.lag_ms - lag_ms).abs() < 10.0, "lag {lag_ms}: got {e:?}");
        }
    }

    #[test]
    fn nothing_is_kept_while_not_recording() {
        let mut est = DelayEstimator::new(DelayEstimatorConfig::default());
        est.set_recording(false);
        for k in 0..600 {
            let t = k as f64 / 30.0;
            est.push_reference_velocity(t, velocity(t));
            est.push_vio_position(t, position(t - 0.14));
            est.push_vio_velocity(t, velocity(t - 0.14));
            est.push_autopilot_clock(t, t);
        }
        assert!(matches!(
            est.estimate(),
            Err(DelayError::NotEnoughData { .. })
        ));
        // on again: a fresh history
        est.set_recording(true);
        for k in 600..1200 {
            let t = k as f64 / 30.0;
            est.push_reference_velocity(t, velocity(t));
            est.push_vio_velocity(t, velocity(t - 0.14));
        }
        let e = est.estimate().unwrap();
        assert!((e.lag_ms - 140.0).abs() < 5.0, "{e:?}");
    }

    #[test]
    fn still_vehicle_is_not_enough_motion() {
        let mut est = DelayEstimator::new(DelayEstimatorConfig::default());
        for k in 0..600 {
            let t = k as f64 / 30.0;
            est.push_reference_velocity(t, Vector3::new(0.001, 0.0, -0.001));
            est.push_vio_position(t, Vector3::new(1.0, 2.0, -1.5));
        }
        assert!(
            matches!(est.estimate(), Err(DelayError::NotEnoughMotion { .. })),
            "{:?}",
            est.estimate()
        );
    }

    #[test]
    fn short_history_is_not_enough_data() {
        let mut est = DelayEstimator::new(DelayEstimatorConfig::default());
        for k in 0..30 {
            let t = k as f64 / 30.0;
            est.push_reference_velocity(t, velocity(t));
            est.push_vio_position(t, position(t));
        }
        assert!(matches!(
            est.estimate(),
            Err(DelayError::NotEnoughData { .. })
        ));
        assert!(matches!(
            DelayEstimator::new(Default::default()).estimate(),
            Err(DelayError::NotEnoughData { .. })
        ));
    }

    #[test]
    fn lag_beyond_range_is_reported() {
        let e = run(0.6, 30.0, 20.0);
        assert!(
            matches!(
                e,
                Err(DelayError::OutOfRange { .. }) | Err(DelayError::Uncorrelated { .. })
            ),
            "{e:?}"
        );
    }

    #[test]
    fn bad_samples_are_dropped() {
        let mut est = DelayEstimator::new(DelayEstimatorConfig::default());
        est.push_vio_position(1.0, Vector3::zeros());
        est.push_vio_position(0.5, Vector3::zeros());
        est.push_vio_position(2.0, Vector3::new(f64::NAN, 0.0, 0.0));
        assert_eq!(est.vio.len(), 1);
    }
}
