//! A PID with a clamped integral and output, for the joint and slider loops (seed: Control,
//! "three linear PID controllers … another PID controller uses the position of the battery").

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PidGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    /// |ki ∫e| never exceeds this (anti-windup), nor does |output|.
    pub limit: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Pid {
    gains: PidGains,
    integral: f64,
    last_error: Option<f64>,
}

impl Pid {
    pub fn new(gains: PidGains) -> Self {
        Pid {
            gains,
            integral: 0.0,
            last_error: None,
        }
    }

    /// The correction for `error` after `dt_s`. A non-finite error or step changes nothing.
    pub fn update(&mut self, error: f64, dt_s: f64) -> f64 {
        let g = self.gains;
        if !(error.is_finite() && dt_s.is_finite() && dt_s > 0.0) {
            return 0.0;
        }
        if g.ki != 0.0 {
            self.integral =
                (self.integral + error * dt_s).clamp(-g.limit / g.ki.abs(), g.limit / g.ki.abs());
        }
        let d = self.last_error.map_or(0.0, |e0| (error - e0) / dt_s);
        self.last_error = Some(error);
        (g.kp * error + g.ki * self.integral + g.kd * d).clamp(-g.limit, g.limit)
    }

    /// Forgets the history (a new target, or feedback that went stale).
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.last_error = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integral_removes_a_constant_offset_and_winds_up_no_further_than_the_limit() {
        let mut pid = Pid::new(PidGains {
            kp: 0.0,
            ki: 2.0,
            kd: 0.0,
            limit: 0.1,
        });
        let mut out = 0.0;
        for _ in 0..10 {
            out = pid.update(0.01, 0.1);
        }
        assert!((out - 0.02).abs() < 1e-12, "{out}");
        for _ in 0..1000 {
            out = pid.update(1.0, 0.1);
        }
        assert!((out - 0.1).abs() < 1e-12);
        // it unwinds at once, not after the windup it refused
        let back = pid.update(-1.0, 0.1);
        assert!(back < 0.1);
        assert_eq!(pid.update(f64::NAN, 0.1), 0.0);
        pid.reset();
        assert_eq!(pid.update(0.0, 0.1), 0.0);
    }

    #[test]
    fn proportional_and_derivative_act_on_the_error() {
        let mut pid = Pid::new(PidGains {
            kp: 2.0,
            ki: 0.0,
            kd: 0.5,
            limit: 10.0,
        });
        assert_eq!(pid.update(1.0, 0.1), 2.0);
        assert!((pid.update(1.5, 0.1) - (3.0 + 2.5)).abs() < 1e-12);
    }
}
