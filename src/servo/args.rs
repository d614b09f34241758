//! Checking `aerograsp servo` arguments before the port is opened, so a bad one is a clear
//! error and nothing reaches the bus: servo ids (0–253; 254 is broadcast, which only `all`
//! may mean), id ranges for a scan, positions (0–1000 units), move times, angle offsets.
//! Values arrive as the strings the user typed so every mistake gets the same one-line message.

use firmware_bridge::lx::units::{MOVE_TIME_MAX_MS, OFFSET_MAX_UNITS, POS_MAX_UNITS};
use firmware_bridge::lx::{Position, MAX_SERVO_ID};

use super::error::ServoError;

/// One servo, or every servo on the bus at once (broadcast).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    One(u8),
    All,
}

fn arg_error(msg: String) -> ServoError {
    ServoError::Arg(msg)
}

fn number(s: &str) -> Option<i64> {
    s.trim().parse::<i64>().ok()
}

/// A servo id, 0–253.
pub fn parse_id(s: &str) -> Result<u8, ServoError> {
    match number(s) {
        Some(v) if (0..=i64::from(MAX_SERVO_ID)).contains(&v) => Ok(v as u8),
        _ => Err(arg_error(format!(
            "bad servo id '{s}': must be 0–{MAX_SERVO_ID}"
        ))),
    }
}

/// A servo id, or `all` for every servo (sent to broadcast).
pub fn parse_target(s: &str) -> Result<Target, ServoError> {
    if s.trim().eq_ignore_ascii_case("all") {
        return Ok(Target::All);
    }
    parse_id(s).map(Target::One).map_err(|_| {
        arg_error(format!(
            "bad servo id '{s}': must be 0–{MAX_SERVO_ID} or 'all'"
        ))
    })
}

/// Ids to scan: `A-B`, a single `A`, or a comma-separated list of those (`1-3,7`), in
/// ascending order without repeats.
pub fn parse_id_ranges(s: &str) -> Result<Vec<u8>, ServoError> {
    let bad = |why: &str| arg_error(format!("bad id range '{s}': {why}"));
    let mut ids = Vec::new();
    for part in s.split(',') {
        let (lo, hi) = match part.split_once('-') {
            Some((a, b)) => (a, b),
            None => (part, part),
        };
        let (lo, hi) = (
            parse_id(lo).map_err(|_| bad("ids must be 0–253, as A-B"))?,
            parse_id(hi).map_err(|_| bad("ids must be 0–253, as A-B"))?,
        );
        if lo > hi {
            return Err(bad("the first id is above the last"));
        }
        ids.extend(lo..=hi);
    }
    ids.sort_unstable();
    ids.dedup();
    Ok(ids)
}

/// A commanded position, 0–1000 units (0–240°).
pub fn parse_position(s: &str) -> Result<Position, ServoError> {
    let out_of_range = || {
        arg_error(format!(
            "position '{s}' is out of range: must be 0–{POS_MAX_UNITS} units (0–240°)"
        ))
    };
    let v = number(s).ok_or_else(out_of_range)?;
    let units = u16::try_from(v).map_err(|_| out_of_range())?;
    Position::from_units(units).map_err(|_| out_of_range())
}

/// A move time, 0–30000 ms.
pub fn parse_time_ms(s: &str) -> Result<u16, ServoError> {
    match number(s) {
        Some(v) if (0..=i64::from(MOVE_TIME_MAX_MS)).contains(&v) => Ok(v as u16),
        _ => Err(arg_error(format!(
            "move time '{s}' is out of range: must be 0–{MOVE_TIME_MAX_MS} ms"
        ))),
    }
}

/// An angle offset, −125–125 units (±30°).
pub fn parse_offset(s: &str) -> Result<i8, ServoError> {
    let max = i64::from(OFFSET_MAX_UNITS);
    match number(s) {
        Some(v) if (-max..=max).contains(&v) => Ok(v as i8),
        _ => Err(arg_error(format!(
            "offset '{s}' is out of range: must be -{max}–{max} units (±30°)"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg<T: std::fmt::Debug>(r: Result<T, ServoError>) -> String {
        r.unwrap_err().to_string()
    }

    #[test]
    fn ids() {
        assert_eq!(parse_id("0").unwrap(), 0);
        assert_eq!(parse_id(" 253 ").unwrap(), 253);
        for bad in ["254", "255", "-1", "abc", "", "1.5", "99999999999999999999"] {
            assert_eq!(
                msg(parse_id(bad)),
                format!("bad servo id '{bad}': must be 0–253")
            );
        }
        assert_eq!(parse_target("ALL").unwrap(), Target::All);
        assert_eq!(parse_target("7").unwrap(), Target::One(7));
        assert_eq!(
            msg(parse_target("254")),
            "bad servo id '254': must be 0–253 or 'all'"
        );
    }

    #[test]
    fn id_ranges() {
        assert_eq!(parse_id_ranges("0-253").unwrap().len(), 254);
        assert_eq!(parse_id_ranges("5").unwrap(), vec![5]);
        assert_eq!(parse_id_ranges("3-5,1,4-6").unwrap(), vec![1, 3, 4, 5, 6]);
        assert_eq!(
            msg(parse_id_ranges("9-2")),
            "bad id range '9-2': the first id is above the last"
        );
        assert_eq!(
            msg(parse_id_ranges("0-254")),
            "bad id range '0-254': ids must be 0–253, as A-B"
        );
        assert!(parse_id_ranges("1-").is_err());
        assert!(parse_id_ranges("").is_err());
    }

    #[test]
    fn positions_times_offsets() {
        assert_eq!(parse_position("1000").unwrap().units(), 1000);
        assert_eq!(parse_position("0").unwrap().units(), 0);
        for bad in ["1001", "-1", "70000", "x"] {
            assert_eq!(
                msg(parse_position(bad)),
                format!("position '{bad}' is out of range: must be 0–1000 units (0–240°)")
            );
        }
        assert_eq!(parse_time_ms("30000").unwrap(), 30000);
        assert_eq!(
            msg(parse_time_ms("30001")),
            "move time '30001' is out of range: must be 0–30000 ms"
        );
        assert_eq!(parse_offset("-125").unwrap(), -125);
        assert_eq!(parse_offset("125").unwrap(), 125);
        assert_eq!(
            msg(parse_offset("126")),
            "offset '126' is out of range: must be -125–125 units (±30°)"
        );
    }
}
