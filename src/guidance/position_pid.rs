//! The companion position loop ([`PositionPid`]): the paper's split, position on the companion,
//! velocity in PX4. A plain struct, stepped by the link's setpoint streamer through
//! [`PositionLaw`] on every tick it sends a [`crate::link::Setpoint::CompanionPosition`].

use nalgebra::Vector3;

use crate::config::OffboardConfig;
use crate::link::PositionLaw;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
}

/// The companion position loop: velocity setpoint = kp·e + ki·∫e + kd·d(e)/dt per axis (the
/// derivative taken on the measurement, so a new target does not kick), then limited — the
/// horizontal vector by its norm to `max_vel_xy_mps`, down-positive z to [−up, +down].
/// Anti-windup: the integral does not grow on an axis whose output is saturated in the direction
/// of its error, and is clamped so ki·∫e alone never exceeds that axis's limit.
#[derive(Debug, Clone)]
pub struct PositionPid {
    pub xy: AxisGains,
    pub z: AxisGains,
    pub max_vel_xy_mps: f64,
    pub max_vel_up_mps: f64,
    pub max_vel_down_mps: f64,
    integral: Vector3<f64>,
    prev_meas: Option<Vector3<f64>>,
}

impl PositionPid {
    pub fn from_config(cfg: &OffboardConfig) -> Self {
        Self {
            xy: AxisGains {
                kp: cfg.pos_kp_xy,
                ki: cfg.pos_ki_xy,
                kd: cfg.pos_kd_xy,
            },
            z: AxisGains {
                kp: cfg.pos_kp_z,
                ki: cfg.pos_ki_z,
                kd: cfg.pos_kd_z,
            },
            max_vel_xy_mps: cfg.max_vel_xy_mps,
            max_vel_up_mps: cfg.max_vel_up_mps,
            max_vel_down_mps: cfg.max_vel_down_mps,
            integral: Vector3::zeros(),
            prev_meas: None,
        }
    }

    pub fn reset(&mut self) {
        self.integral = Vector3::zeros();
        self.prev_meas = None;
    }

    pub fn integral(&self) -> Vector3<f64> {
        self.integral
    }

    fn gains(&self, axis: usize) -> AxisGains {
        if axis < 2 {
            self.xy
        } else {
            self.z
        }
    }

    fn limit(&self, v: Vector3<f64>) -> Vector3<f64> {
        let mut out = v;
        let h = (v.x * v.x + v.y * v.y).sqrt();
        if h > self.max_vel_xy_mps && h > 0.0 {
            let s = self.max_vel_xy_mps / h;
            out.x *= s;
            out.y *= s;
        }
        out.z = v.z.clamp(-self.max_vel_up_mps, self.max_vel_down_mps);
        out
    }

    fn axis_limit(&self, axis: usize) -> f64 {
        match axis {
            0 | 1 => self.max_vel_xy_mps,
            _ => self.max_vel_up_mps.max(self.max_vel_down_mps),
        }
    }

    /// One step: `dt_s` since the last call, target and measured position (NED, m). Returns the
    /// velocity setpoint (NED, m/s).
    pub fn update(&mut self, dt_s: f64, p_sp: Vector3<f64>, p_meas: Vector3<f64>) -> Vector3<f64> {
        let dt = if dt_s.is_finite() && dt_s > 0.0 {
            dt_s.min(0.5)
        } else {
            0.0
        };
        let e = p_sp - p_meas;
        let d_meas = match (self.prev_meas, dt > 0.0) {
            (Some(prev), true) => (p_meas - prev) / dt,
            _ => Vector3::zeros(),
        };
        self.prev_meas = Some(p_meas);
        let output = |integral: &Vector3<f64>, this: &Self| {
            Vector3::from_fn(|i, _| {
                let g = this.gains(i);
                g.kp * e[i] + g.ki * integral[i] - g.kd * d_meas[i]
            })
        };
        let mut candidate = self.integral + e * dt;
        for i in 0..3 {
            let g = self.gains(i);
            if g.ki > 0.0 {
                let cap = self.axis_limit(i) / g.ki;
                candidate[i] = candidate[i].clamp(-cap, cap);
            } else {
                candidate[i] = 0.0;
            }
        }
        let raw = output(&candidate, self);
        let limited = self.limit(raw);
        for i in 0..3 {
            let saturated = (raw[i] - limited[i]).abs() > 1e-12;
            if saturated && e[i] * raw[i] > 0.0 {
                candidate[i] = self.integral[i];
            }
        }
        self.integral = candidate;
        self.limit(output(&self.integral, self))
    }
}

impl PositionLaw for PositionPid {
    fn step(
        &mut self,
        dt_s: f64,
        p_sp_ned_m: Vector3<f64>,
        p_meas_ned_m: Vector3<f64>,
    ) -> Vector3<f64> {
        self.update(dt_s, p_sp_ned_m, p_meas_ned_m)
    }
    fn reset(&mut self) {
        PositionPid::reset(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> OffboardConfig {
        OffboardConfig {
            rate_hz: 50.0,
            prestream_s: 1.0,
            pos_kp_xy: 1.0,
            pos_ki_xy: 0.5,
            pos_kd_xy: 0.0,
            pos_kp_z: 1.0,
            pos_ki_z: 0.0,
            pos_kd_z: 0.2,
            max_vel_xy_mps: 1.0,
            max_vel_up_mps: 0.7,
            max_vel_down_mps: 0.5,
        }
    }

    #[test]
    fn pid_proportional_and_limits() {
        let mut pid = PositionPid::from_config(&OffboardConfig {
            pos_ki_xy: 0.0,
            ..cfg()
        });
        let v = pid.update(0.02, Vector3::new(0.3, 0.0, 0.0), Vector3::zeros());
        assert!((v.x - 0.3).abs() < 1e-9);
        // Far away: horizontal speed limited by norm, direction kept.
        let v = pid.update(0.02, Vector3::new(3.0, 4.0, 0.0), Vector3::zeros());
        assert!(((v.x * v.x + v.y * v.y).sqrt() - 1.0).abs() < 1e-9);
        assert!((v.y / v.x - 4.0 / 3.0).abs() < 1e-9);
        // Up (negative z in NED) limited to 0.7, down to 0.5.
        pid.reset();
        let v = pid.update(0.02, Vector3::new(0.0, 0.0, -10.0), Vector3::zeros());
        assert!((v.z + 0.7).abs() < 1e-9);
        pid.reset();
        let v = pid.update(0.02, Vector3::new(0.0, 0.0, 10.0), Vector3::zeros());
        assert!((v.z - 0.5).abs() < 1e-9);
    }

    #[test]
    fn pid_integral_removes_steady_error_and_does_not_wind_up() {
        let mut pid = PositionPid::from_config(&cfg());
        // Small error: the integral grows.
        for _ in 0..50 {
            pid.update(0.02, Vector3::new(0.1, 0.0, 0.0), Vector3::zeros());
        }
        assert!(
            (pid.integral().x - 0.1).abs() < 1e-9,
            "{}",
            pid.integral().x
        );
        // Saturated for a long time: the integral must not grow.
        pid.reset();
        for _ in 0..500 {
            let v = pid.update(0.02, Vector3::new(10.0, 0.0, 0.0), Vector3::zeros());
            assert!((v.x - 1.0).abs() < 1e-9);
        }
        assert!(
            pid.integral().x.abs() < 1e-9,
            "wound up to {}",
            pid.integral().x
        );
        // So reaching the target gives no overshoot command.
        let v = pid.update(
            0.02,
            Vector3::new(10.0, 0.0, 0.0),
            Vector3::new(10.0, 0.0, 0.0),
        );
        assert!(v.x.abs() < 1e-6);
    }

    #[test]
    fn pid_derivative_on_measurement() {
        let mut pid = PositionPid::from_config(&cfg());
        pid.update(0.1, Vector3::zeros(), Vector3::zeros());
        // Moving down at 1 m/s (z growing) with kd_z 0.2: the D term pushes up (−0.2) on top of P.
        let v = pid.update(0.1, Vector3::zeros(), Vector3::new(0.0, 0.0, 0.1));
        assert!((v.z - (-0.1 - 0.2)).abs() < 1e-9, "{}", v.z);
    }
}
