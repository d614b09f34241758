//! PX4's custom_mode word (main mode bits 16–23, sub mode bits 24–31) and the DO_SET_MODE form.

/// A PX4 flight mode as main/sub mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Px4Mode {
    Manual,
    Altctl,
    Posctl,
    AutoTakeoff,
    AutoLoiter,
    AutoMission,
    AutoRtl,
    AutoLand,
    Acro,
    Offboard,
    Stabilized,
    /// Anything else, kept as decoded.
    Other { main: u8, sub: u8 },
}
