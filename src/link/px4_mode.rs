//! PX4's custom_mode word (main mode bits 16–23, sub mode bits 24–31) and the DO_SET_MODE form.
//!
//! PX4 packs `union px4_custom_mode { u16 reserved; u8 main_mode; u8 sub_mode; }` into the
//! HEARTBEAT's custom_mode, but MAV_CMD_DO_SET_MODE takes main and sub as separate params
//! (param2, param3). Sending the packed word in param2 truncates to 0 and is silently a no-op, so
//! both directions live here with PX4's own numbers in the tests.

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
    Other {
        main: u8,
        sub: u8,
    },
}

/// PX4 main modes (`px4_custom_mode.h`).
pub const MAIN_MANUAL: u8 = 1;
pub const MAIN_ALTCTL: u8 = 2;
pub const MAIN_POSCTL: u8 = 3;
pub const MAIN_AUTO: u8 = 4;
pub const MAIN_ACRO: u8 = 5;
pub const MAIN_OFFBOARD: u8 = 6;
pub const MAIN_STABILIZED: u8 = 7;
/// PX4 AUTO sub modes.
pub const SUB_AUTO_TAKEOFF: u8 = 2;
pub const SUB_AUTO_LOITER: u8 = 3;
pub const SUB_AUTO_MISSION: u8 = 4;
pub const SUB_AUTO_RTL: u8 = 5;
pub const SUB_AUTO_LAND: u8 = 6;

/// MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: must be set in DO_SET_MODE's param1.
pub const MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: u8 = 1;

impl Px4Mode {
    /// (main, sub) as PX4 numbers them.
    pub fn main_sub(self) -> (u8, u8) {
        match self {
            Px4Mode::Manual => (MAIN_MANUAL, 0),
            Px4Mode::Altctl => (MAIN_ALTCTL, 0),
            Px4Mode::Posctl => (MAIN_POSCTL, 0),
            Px4Mode::AutoTakeoff => (MAIN_AUTO, SUB_AUTO_TAKEOFF),
            Px4Mode::AutoLoiter => (MAIN_AUTO, SUB_AUTO_LOITER),
            Px4Mode::AutoMission => (MAIN_AUTO, SUB_AUTO_MISSION),
            Px4Mode::AutoRtl => (MAIN_AUTO, SUB_AUTO_RTL),
            Px4Mode::AutoLand => (MAIN_AUTO, SUB_AUTO_LAND),
            Px4Mode::Acro => (MAIN_ACRO, 0),
            Px4Mode::Offboard => (MAIN_OFFBOARD, 0),
            Px4Mode::Stabilized => (MAIN_STABILIZED, 0),
            Px4Mode::Other { main, sub } => (main, sub),
        }
    }

    /// From (main, sub). Modes without sub modes ignore `sub` as PX4's HEARTBEAT leaves it 0.
    pub fn from_main_sub(main: u8, sub: u8) -> Px4Mode {
        match (main, sub) {
            (MAIN_MANUAL, 0) => Px4Mode::Manual,
            (MAIN_ALTCTL, 0) => Px4Mode::Altctl,
            (MAIN_POSCTL, 0) => Px4Mode::Posctl,
            (MAIN_AUTO, SUB_AUTO_TAKEOFF) => Px4Mode::AutoTakeoff,
            (MAIN_AUTO, SUB_AUTO_LOITER) => Px4Mode::AutoLoiter,
            (MAIN_AUTO, SUB_AUTO_MISSION) => Px4Mode::AutoMission,
            (MAIN_AUTO, SUB_AUTO_RTL) => Px4Mode::AutoRtl,
            (MAIN_AUTO, SUB_AUTO_LAND) => Px4Mode::AutoLand,
            (MAIN_ACRO, 0) => Px4Mode::Acro,
            (MAIN_OFFBOARD, 0) => Px4Mode::Offboard,
            (MAIN_STABILIZED, 0) => Px4Mode::Stabilized,
            (main, sub) => Px4Mode::Other { main, sub },
        }
    }

    /// The packed HEARTBEAT custom_mode word.
    pub fn to_custom_mode(self) -> u32 {
        let (main, sub) = self.main_sub();
        ((main as u32) << 16) | ((sub as u32) << 24)
    }

    /// Decodes a HEARTBEAT custom_mode word (the reserved low 16 bits are ignored).
    pub fn from_custom_mode(custom_mode: u32) -> Px4Mode {
        Px4Mode::from_main_sub(
            ((custom_mode >> 16) & 0xff) as u8,
            (custom_mode >> 24) as u8,
        )
    }

    /// MAV_CMD_DO_SET_MODE params in PX4's form: param1 = base_mode with CUSTOM_MODE_ENABLED,
    /// param2 = main mode, param3 = sub mode (never the packed word).
    pub fn do_set_mode_params(self) -> [f32; 7] {
        let (main, sub) = self.main_sub();
        [
            MAV_MODE_FLAG_CUSTOM_MODE_ENABLED as f32,
            main as f32,
            sub as f32,
            0.0,
            0.0,
            0.0,
            0.0,
        ]
    }

    /// PX4's display name, e.g. "AUTO.LAND".
    pub fn name(self) -> String {
        match self {
            Px4Mode::Manual => "MANUAL".into(),
            Px4Mode::Altctl => "ALTCTL".into(),
            Px4Mode::Posctl => "POSCTL".into(),
            Px4Mode::AutoTakeoff => "AUTO.TAKEOFF".into(),
            Px4Mode::AutoLoiter => "AUTO.LOITER".into(),
            Px4Mode::AutoMission => "AUTO.MISSION".into(),
            Px4Mode::AutoRtl => "AUTO.RTL".into(),
            Px4Mode::AutoLand => "AUTO.LAND".into(),
            Px4Mode::Acro => "ACRO".into(),
            Px4Mode::Offboard => "OFFBOARD".into(),
            Px4Mode::Stabilized => "STABILIZED".into(),
            Px4Mode::Other { main, sub } => format!("main {main} sub {sub}"),
        }
    }
}

impl std::fmt::Display for Px4Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [Px4Mode; 11] = [
        Px4Mode::Manual,
        Px4Mode::Altctl,
        Px4Mode::Posctl,
        Px4Mode::AutoTakeoff,
        Px4Mode::AutoLoiter,
        Px4Mode::AutoMission,
        Px4Mode::AutoRtl,
        Px4Mode::AutoLand,
        Px4Mode::Acro,
        Px4Mode::Offboard,
        Px4Mode::Stabilized,
    ];

    #[test]
    fn packed_values_match_px4() {
        assert_eq!(Px4Mode::Offboard.to_custom_mode(), 0x0006_0000);
        assert_eq!(Px4Mode::Offboard.to_custom_mode(), 393_216);
        assert_eq!(Px4Mode::Posctl.to_custom_mode(), 0x0003_0000);
        assert_eq!(Px4Mode::Altctl.to_custom_mode(), 0x0002_0000);
        assert_eq!(Px4Mode::AutoTakeoff.to_custom_mode(), 0x0204_0000);
        assert_eq!(Px4Mode::AutoLoiter.to_custom_mode(), 0x0304_0000);
        assert_eq!(Px4Mode::AutoMission.to_custom_mode(), 0x0404_0000);
        assert_eq!(Px4Mode::AutoRtl.to_custom_mode(), 0x0504_0000);
        assert_eq!(Px4Mode::AutoLand.to_custom_mode(), 0x0604_0000);
    }

    #[test]
    fn decode_round_trip() {
        for m in ALL {
            assert_eq!(Px4Mode::from_custom_mode(m.to_custom_mode()), m);
        }
        assert_eq!(
            Px4Mode::from_custom_mode(0x0904_0000),
            Px4Mode::Other { main: 4, sub: 9 }
        );
        // The reserved low half does not change the mode.
        assert_eq!(Px4Mode::from_custom_mode(0x0604_1234), Px4Mode::AutoLand);
    }

    #[test]
    fn do_set_mode_uses_main_and_sub_not_packed() {
        let p = Px4Mode::Offboard.do_set_mode_params();
        assert_eq!(p[0], 1.0);
        assert_eq!(p[1], 6.0);
        assert_eq!(p[2], 0.0);
        let p = Px4Mode::AutoLand.do_set_mode_params();
        assert_eq!((p[1], p[2]), (4.0, 6.0));
        let p = Px4Mode::AutoLoiter.do_set_mode_params();
        assert_eq!((p[1], p[2]), (4.0, 3.0));
        for m in ALL {
            assert!(m.do_set_mode_params()[1] < 256.0, "{m} sends a packed word");
        }
    }

    #[test]
    fn names() {
        assert_eq!(Px4Mode::AutoLand.to_string(), "AUTO.LAND");
        assert_eq!(
            Px4Mode::Other { main: 10, sub: 0 }.to_string(),
            "main 10 sub 0"
        );
    }
}
