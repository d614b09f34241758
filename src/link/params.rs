//! Typed PX4 parameters (bytewise encoding: INT32 bit-copied into the float field).

use std::time::Duration;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum ParamValue {
    Int32(i32),
    Real32(f32),
}

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum ParamError {
    #[error("param {name}: no PARAM_VALUE after {attempts} tries (timeout {timeout:?})")]
    Timeout { name: String, attempts: u32, timeout: Duration },
    #[error("param {name}: name longer than 16 bytes")]
    NameTooLong { name: String },
    #[error("param {name}: autopilot answered {got:?}, expected {wanted:?}")]
    Mismatch { name: String, wanted: ParamValue, got: ParamValue },
    #[error("param {name}: link is down")]
    LinkDown { name: String },
}
