//! Units of the LX protocol and their conversions: position 0..=1000 units ↔ 0..=240°
//! (0.24°/unit, 500 = centre), angle offset −125..=125 units ↔ ±30°, move time 0..=30000 ms,
//! voltages in mV, temperatures in °C (\[LXPDF\] cmd 1, 17, 22, 24).
//!
//! Commanded positions are range-checked here; positions read back are plain signed units
//! because POS_READ "may be negative".

use super::CommandError;

/// Degrees per position unit.
pub const DEG_PER_UNIT: f64 = 0.24;
/// Highest commandable position (240°).
pub const POS_MAX_UNITS: u16 = 1000;
/// The middle of the range (120°).
pub const POS_CENTRE_UNITS: u16 = 500;
/// Longest move time MOVE_TIME_WRITE accepts.
pub const MOVE_TIME_MAX_MS: u16 = 30_000;
/// Angle offset bound in units (±30°).
pub const OFFSET_MAX_UNITS: i8 = 125;
/// Degrees per offset unit (30° / 125).
pub const OFFSET_DEG_PER_UNIT: f64 = 30.0 / 125.0;
/// Voltage limit range for VIN_LIMIT_WRITE.
pub const VIN_LIMIT_MIN_MV: u16 = 4_500;
pub const VIN_LIMIT_MAX_MV: u16 = 12_000;
/// Temperature limit range for TEMP_MAX_LIMIT_WRITE.
pub const TEMP_LIMIT_MIN_C: u8 = 50;
pub const TEMP_LIMIT_MAX_C: u8 = 100;
/// Motor-mode speed bound (sign = direction; its physical unit is unconfirmed).
pub const MOTOR_SPEED_MAX: i16 = 1000;

/// A commandable servo position, 0..=1000 units (0..=240°).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Position(u16);

impl Position {
    pub const CENTRE: Position = Position(POS_CENTRE_UNITS);

    pub fn from_units(units: u16) -> Result<Position, CommandError> {
        if units > POS_MAX_UNITS {
            return Err(CommandError::out_of_range(
                "position",
                format!("{units} units"),
                "0..=1000 units",
            ));
        }
        Ok(Position(units))
    }

    /// From degrees on the servo's own scale (0° = unit 0), rounded to the nearest unit.
    pub fn from_deg(deg: f64) -> Result<Position, CommandError> {
        let units = (deg / DEG_PER_UNIT).round();
        if !(0.0..=f64::from(POS_MAX_UNITS)).contains(&units) {
            return Err(CommandError::out_of_range(
                "position",
                format!("{deg}°"),
                "0..=240°",
            ));
        }
        Ok(Position(units as u16))
    }

    pub fn from_rad(rad: f64) -> Result<Position, CommandError> {
        Position::from_deg(rad.to_degrees())
    }

    /// From an angle about the centre of the range (0 rad = unit 500), which is how joint angles
    /// are usually zeroed.
    pub fn from_centred_rad(rad: f64) -> Result<Position, CommandError> {
        Position::from_deg(rad.to_degrees() + f64::from(POS_CENTRE_UNITS) * DEG_PER_UNIT)
    }

    pub fn units(self) -> u16 {
        self.0
    }

    pub fn deg(self) -> f64 {
        units_to_deg(self.0 as i16)
    }

    pub fn rad(self) -> f64 {
        self.deg().to_radians()
    }
}

/// Degrees on the servo's scale for a (possibly negative) position reading.
pub fn units_to_deg(units: i16) -> f64 {
    f64::from(units) * DEG_PER_UNIT
}

pub fn units_to_rad(units: i16) -> f64 {
    units_to_deg(units).to_radians()
}

/// Radians about the centre (unit 500 = 0 rad) for a position reading.
pub fn units_to_centred_rad(units: i16) -> f64 {
    (f64::from(units) - f64::from(POS_CENTRE_UNITS)) * DEG_PER_UNIT.to_radians()
}

/// Angle offset units for ANGLE_OFFSET_ADJUST from degrees (±30°), rounded.
pub fn offset_deg_to_units(deg: f64) -> Result<i8, CommandError> {
    let units = (deg / OFFSET_DEG_PER_UNIT).round();
    let max = f64::from(OFFSET_MAX_UNITS);
    if !(-max..=max).contains(&units) {
        return Err(CommandError::out_of_range(
            "angle offset",
            format!("{deg}°"),
            "-30..=30°",
        ));
    }
    Ok(units as i8)
}

pub fn offset_units_to_deg(units: i8) -> f64 {
    f64::from(units) * OFFSET_DEG_PER_UNIT
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degree_conversions() {
        assert_eq!(Position::from_deg(120.0).unwrap(), Position::CENTRE);
        assert_eq!(Position::from_deg(240.0).unwrap().units(), 1000);
        assert_eq!(Position::from_deg(0.13).unwrap().units(), 1);
        assert_eq!(Position::from_centred_rad(0.0).unwrap().units(), 500);
        assert_eq!(
            Position::from_centred_rad(-(30f64.to_radians()))
                .unwrap()
                .units(),
            375
        );
        assert!((Position::from_units(250).unwrap().deg() - 60.0).abs() < 1e-9);
        assert!((units_to_deg(-5) + 1.2).abs() < 1e-9);
        assert!(units_to_centred_rad(500).abs() < 1e-12);
        assert!((units_to_rad(1000) - 240f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn out_of_range_positions_are_named() {
        let e = Position::from_deg(250.0).unwrap_err();
        assert_eq!(e.to_string(), "position 250° is outside 0..=240°");
        assert!(Position::from_deg(f64::NAN).is_err());
        assert!(Position::from_deg(-0.5).is_err());
        assert_eq!(
            Position::from_units(1001).unwrap_err().to_string(),
            "position 1001 units is outside 0..=1000 units"
        );
    }

    #[test]
    fn offsets() {
        assert_eq!(offset_deg_to_units(30.0).unwrap(), 125);
        assert_eq!(offset_deg_to_units(-2.4).unwrap(), -10);
        assert!(offset_deg_to_units(31.0).is_err());
        assert!((offset_units_to_deg(-125) + 30.0).abs() < 1e-9);
    }
}
