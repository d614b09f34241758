//! Typed PX4 parameters (bytewise encoding: INT32 bit-copied into the float field).
//!
//! PX4's parameter protocol is bytewise: an INT32 value travels as the float whose *bits* are the
//! integer (`f32::from_bits(v as u32)`), never as the numerically equal float. Sending 3.0 to
//! EKF2_EV_CTRL stores 1077936128 and turns EV fusion off while a GCS still shows "3". The
//! encoding, the EKF2 preflight comparison and the preflight driver live here.

use std::time::Duration;

use mavlink::dialects::common::MavParamType;

use crate::config::Ekf2Config;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum ParamValue {
    Int32(i32),
    Real32(f32),
}

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum ParamError {
    #[error("param {name}: no PARAM_VALUE after {attempts} tries (timeout {timeout:?})")]
    Timeout {
        name: String,
        attempts: u32,
        timeout: Duration,
    },
    #[error("param {name}: name longer than 16 bytes")]
    NameTooLong { name: String },
    #[error("param {name}: autopilot answered {got:?}, expected {wanted:?}")]
    Mismatch {
        name: String,
        wanted: ParamValue,
        got: ParamValue,
    },
    #[error("param {name}: link is down")]
    LinkDown { name: String },
}

impl ParamValue {
    /// The PARAM_SET / PARAM_VALUE float field and type, bytewise.
    pub fn to_wire(self) -> (f32, MavParamType) {
        match self {
            ParamValue::Int32(v) => (f32::from_bits(v as u32), MavParamType::MAV_PARAM_TYPE_INT32),
            ParamValue::Real32(v) => (v, MavParamType::MAV_PARAM_TYPE_REAL32),
        }
    }

    /// Decodes a PARAM_VALUE bytewise. Smaller integer types sit in the low bytes of the same
    /// bits; PX4 only uses INT32 and REAL32 (and UINT32 for `_HASH_CHECK`). `None` for 64-bit types,
    /// which cannot travel in a float.
    pub fn from_wire(value: f32, ty: MavParamType) -> Option<ParamValue> {
        let bits = value.to_bits();
        Some(match ty {
            MavParamType::MAV_PARAM_TYPE_REAL32 => ParamValue::Real32(value),
            MavParamType::MAV_PARAM_TYPE_INT32 | MavParamType::MAV_PARAM_TYPE_UINT32 => {
                ParamValue::Int32(bits as i32)
            }
            MavParamType::MAV_PARAM_TYPE_INT16 => ParamValue::Int32(bits as u16 as i16 as i32),
            MavParamType::MAV_PARAM_TYPE_UINT16 => ParamValue::Int32(bits as u16 as i32),
            MavParamType::MAV_PARAM_TYPE_INT8 => ParamValue::Int32(bits as u8 as i8 as i32),
            MavParamType::MAV_PARAM_TYPE_UINT8 => ParamValue::Int32(bits as u8 as i32),
            _ => return None,
        })
    }

    /// Equal as PX4 would store them: same type, ints exactly, floats within 1e-4 relative
    /// (the config holds f64, the wire f32).
    pub fn matches(self, other: ParamValue) -> bool {
        match (self, other) {
            (ParamValue::Int32(a), ParamValue::Int32(b)) => a == b,
            (ParamValue::Real32(a), ParamValue::Real32(b)) => {
                (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1.0)
            }
            _ => false,
        }
    }
}

impl std::fmt::Display for ParamValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParamValue::Int32(v) => write!(f, "{v} (INT32)"),
            ParamValue::Real32(v) => write!(f, "{v} (REAL32)"),
        }
    }
}

/// The 16-byte param_id: NUL-padded, no terminator when exactly 16 long.
pub fn encode_name(name: &str) -> Result<[u8; 16], ParamError> {
    let bytes = name.as_bytes();
    if bytes.len() > 16 {
        return Err(ParamError::NameTooLong {
            name: name.to_string(),
        });
    }
    let mut out = [0u8; 16];
    out[..bytes.len()].copy_from_slice(bytes);
    Ok(out)
}

/// The name from a param_id (up to the first NUL; invalid UTF-8 gives an empty name, which
/// matches nothing).
pub fn decode_name(raw: &[u8]) -> String {
    let end = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
    std::str::from_utf8(&raw[..end]).unwrap_or("").to_string()
}

/// A parameter that differs from what the config wants.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Mismatch {
    pub name: String,
    pub expected: ParamValue,
    /// `None` when the autopilot did not report it.
    pub actual: Option<ParamValue>,
}

impl std::fmt::Display for Mismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.actual {
            Some(a) => write!(f, "{} is {a}, expected {}", self.name, self.expected),
            None => write!(f, "{} is missing, expected {}", self.name, self.expected),
        }
    }
}

/// A parameter the preflight wrote.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Applied {
    pub name: String,
    pub from: Option<ParamValue>,
    pub to: ParamValue,
    /// PX4 only uses it after a reboot (EKF2_HGT_REF).
    pub reboot_required: bool,
}

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum PreflightError {
    #[error("ekf2 preflight: {} parameter(s) differ: {}", .0.len(), .0.iter().map(|m| m.to_string()).collect::<Vec<_>>().join("; "))]
    Mismatches(Vec<Mismatch>),
    #[error("ekf2 preflight: vehicle is armed; parameters are only written disarmed")]
    Armed,
    #[error("ekf2 preflight: {0}")]
    Param(#[from] ParamError),
}

/// What `[ekf2]` asks of PX4, with PX4's types.
pub fn ekf2_expected(cfg: &Ekf2Config) -> Vec<(&'static str, ParamValue)> {
    vec![
        ("EKF2_EV_CTRL", ParamValue::Int32(cfg.ev_ctrl)),
        ("EKF2_HGT_REF", ParamValue::Int32(cfg.hgt_ref)),
        ("EKF2_EV_DELAY", ParamValue::Real32(cfg.ev_delay_ms as f32)),
        ("COM_OF_LOSS_T", ParamValue::Real32(cfg.of_loss_t_s as f32)),
        ("COM_OBL_RC_ACT", ParamValue::Int32(cfg.obl_rc_act)),
    ]
}

/// Parameters PX4 reads only at boot.
///
/// Not EKF2_EV_DELAY, although PX4's metadata marks it `reboot_required`: EKF2 subtracts the
/// live value from every vision sample (`estimator_interface.cpp`, `setExtVisionData`), and only
/// the observation horizon, EKF2_DELAY_MAX, is sized at boot (the airframe sets it to 250 ms, so
/// any VIO delay up to that takes effect at once). Measured against PX4 b67c65bfe6 SITL.
pub fn reboot_required(name: &str) -> bool {
    matches!(name, "EKF2_HGT_REF")
}

/// Compares what the autopilot reported with the config. A type mismatch (e.g. EKF2_EV_CTRL
/// stored as REAL32) is a mismatch too.
pub fn ekf2_mismatches(expected: &Ekf2Config, actual: &[(String, ParamValue)]) -> Vec<Mismatch> {
    ekf2_expected(expected)
        .into_iter()
        .filter_map(|(name, want)| {
            let got = actual.iter().find(|(n, _)| n == name).map(|(_, v)| *v);
            match got {
                Some(g) if want.matches(g) => None,
                _ => Some(Mismatch {
                    name: name.to_string(),
                    expected: want,
                    actual: got,
                }),
            }
        })
        .collect()
}

/// Reads the EKF2/commander parameters the mission depends on; with `cfg.apply` writes the ones
/// that differ (disarmed only) and returns what it changed, otherwise returns the mismatches as
/// an error. An empty `Ok` means everything already matched.
pub async fn ekf2_preflight(
    link: &super::Link,
    cfg: &Ekf2Config,
) -> Result<Vec<Applied>, PreflightError> {
    let mut actual = Vec::new();
    for (name, _) in ekf2_expected(cfg) {
        match link.param_get(name).await {
            Ok(v) => actual.push((name.to_string(), v)),
            // PX4 does not answer for an unknown name: report it as missing, not as a link fault.
            Err(ParamError::Timeout { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }
    let mismatches = ekf2_mismatches(cfg, &actual);
    if mismatches.is_empty() {
        return Ok(Vec::new());
    }
    if !cfg.apply {
        return Err(PreflightError::Mismatches(mismatches));
    }
    if link.telemetry().borrow().armed {
        return Err(PreflightError::Armed);
    }
    let mut applied = Vec::new();
    for m in mismatches {
        let echoed = link.param_set(&m.name, m.expected).await?;
        tracing::info!(param = %m.name, value = %echoed, "ekf2 preflight: parameter written");
        applied.push(Applied {
            reboot_required: reboot_required(&m.name),
            name: m.name,
            from: m.actual,
            to: echoed,
        });
    }
    Ok(applied)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Ekf2Config {
        Ekf2Config {
            apply: true,
            ev_ctrl: 3,
            hgt_ref: 2,
            ev_delay_ms: 140.0,
            of_loss_t_s: 1.0,
            obl_rc_act: 4,
        }
    }

    #[test]
    fn int32_is_bytewise() {
        let (f, ty) = ParamValue::Int32(3).to_wire();
        assert_eq!(ty, MavParamType::MAV_PARAM_TYPE_INT32);
        assert_eq!(f.to_bits(), 3);
        assert_ne!(f, 3.0);
        assert_eq!(ParamValue::from_wire(f, ty), Some(ParamValue::Int32(3)));
        let (f, _) = ParamValue::Int32(-1).to_wire();
        assert_eq!(f.to_bits(), 0xffff_ffff);
        // The classic bug: 3.0 read back as INT32 is 1077936128.
        assert_eq!(
            ParamValue::from_wire(3.0, MavParamType::MAV_PARAM_TYPE_INT32),
            Some(ParamValue::Int32(1_077_936_128))
        );
    }

    #[test]
    fn real32_is_plain() {
        let (f, ty) = ParamValue::Real32(140.0).to_wire();
        assert_eq!((f, ty), (140.0, MavParamType::MAV_PARAM_TYPE_REAL32));
        assert_eq!(
            ParamValue::from_wire(f, ty),
            Some(ParamValue::Real32(140.0))
        );
    }

    #[test]
    fn names() {
        assert_eq!(
            &encode_name("EKF2_EV_CTRL").unwrap()[..13],
            b"EKF2_EV_CTRL\0"
        );
        assert_eq!(encode_name("SIXTEEN_CHARS_XX").unwrap().len(), 16);
        assert!(matches!(
            encode_name("SEVENTEEN_CHARS_X"),
            Err(ParamError::NameTooLong { .. })
        ));
        assert_eq!(decode_name(b"COM_OF_LOSS_T\0\0\0"), "COM_OF_LOSS_T");
        assert_eq!(decode_name(b"SIXTEEN_CHARS_XX"), "SIXTEEN_CHARS_XX");
    }

    #[test]
    fn mismatches_found() {
        let actual = vec![
            ("EKF2_EV_CTRL".to_string(), ParamValue::Int32(3)),
            ("EKF2_HGT_REF".to_string(), ParamValue::Int32(1)),
            ("EKF2_EV_DELAY".to_string(), ParamValue::Real32(140.00001)),
            // Stored as the float bits of 1.0 by a bad client: a type mismatch.
            ("COM_OF_LOSS_T".to_string(), ParamValue::Int32(1)),
        ];
        let m = ekf2_mismatches(&cfg(), &actual);
        let names: Vec<_> = m.iter().map(|m| m.name.as_str()).collect();
        assert_eq!(names, ["EKF2_HGT_REF", "COM_OF_LOSS_T", "COM_OBL_RC_ACT"]);
        assert_eq!(m[2].actual, None);
        assert_eq!(
            m[0].to_string(),
            "EKF2_HGT_REF is 1 (INT32), expected 2 (INT32)"
        );
    }

    #[test]
    fn all_match() {
        let actual: Vec<_> = ekf2_expected(&cfg())
            .into_iter()
            .map(|(n, v)| (n.to_string(), v))
            .collect();
        assert!(ekf2_mismatches(&cfg(), &actual).is_empty());
    }
}
