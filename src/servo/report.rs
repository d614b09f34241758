//! What `aerograsp servo` prints: a short text for people and, with `--json`, one JSON object
//! per command for scripts. Positions and offsets are given in the servo's units and in degrees.

use firmware_bridge::lx::units::{offset_units_to_deg, units_to_deg};
use firmware_bridge::lx::Position;
use serde_json::{json, Value};

use super::args::Target;
use super::commands::{OffsetOutcome, Reading};

/// Degrees to two decimals: 0.24°/unit needs no more, and JSON then reads `120.0`, not
/// `119.99999999999999`.
fn deg2(deg: f64) -> f64 {
    (deg * 100.0).round() / 100.0
}

fn ids_text(ids: &[u8]) -> String {
    ids.iter().map(u8::to_string).collect::<Vec<_>>().join(" ")
}

pub fn scan_json(found: &[u8]) -> Value {
    json!({ "found": found })
}

pub fn scan_text(found: &[u8], asked: &[u8]) -> String {
    let range = match (asked.first(), asked.last()) {
        (Some(a), Some(b)) if a != b => format!("{a}-{b}"),
        (Some(a), _) => a.to_string(),
        _ => String::new(),
    };
    match found.len() {
        0 => format!("no servo answered on ids {range}"),
        1 => format!("found 1 servo: {}", ids_text(found)),
        n => format!("found {n} servos: {}", ids_text(found)),
    }
}

fn mode_name(r: &Reading) -> &'static str {
    if r.motor {
        "motor"
    } else {
        "servo"
    }
}

pub fn read_json(r: &Reading) -> Value {
    json!({
        "id": r.id,
        "pos_units": r.pos_units,
        "pos_deg": deg2(units_to_deg(r.pos_units)),
        "vin_mv": r.vin_mv,
        "temp_c": r.temp_c,
        "loaded": r.loaded,
        "offset_units": r.offset_units,
        "limit_min_units": r.limit_min_units,
        "limit_max_units": r.limit_max_units,
        "mode": mode_name(r),
        "motor_speed": r.motor_speed,
    })
}

pub fn read_text(r: &Reading) -> String {
    let limit_deg = |u: u16| deg2(units_to_deg(u as i16));
    let mode = if r.motor {
        format!("motor, speed {}", r.motor_speed)
    } else {
        "servo".to_string()
    };
    [
        format!("servo {}", r.id),
        format!(
            "  position     {} units ({:.2}°)",
            r.pos_units,
            deg2(units_to_deg(r.pos_units))
        ),
        format!("  voltage      {} mV", r.vin_mv),
        format!("  temperature  {} °C", r.temp_c),
        format!(
            "  torque       {}",
            if r.loaded {
                "on (loaded)"
            } else {
                "off (unloaded)"
            }
        ),
        format!(
            "  offset       {} units ({:.2}°)",
            r.offset_units,
            deg2(offset_units_to_deg(r.offset_units))
        ),
        format!(
            "  limits       {}–{} units ({:.2}–{:.2}°)",
            r.limit_min_units,
            r.limit_max_units,
            limit_deg(r.limit_min_units),
            limit_deg(r.limit_max_units)
        ),
        format!("  mode         {mode}"),
    ]
    .join("\n")
}

pub fn move_json(id: u8, pos: Position, time_ms: u16) -> Value {
    json!({ "id": id, "pos_units": pos.units(), "pos_deg": deg2(pos.deg()), "time_ms": time_ms })
}

pub fn move_text(id: u8, pos: Position, time_ms: u16) -> String {
    format!(
        "servo {id}: moving to {} units ({:.2}°) in {time_ms} ms",
        pos.units(),
        deg2(pos.deg())
    )
}

pub fn set_id_json(old: u8, new: u8) -> Value {
    json!({ "old": old, "new": new })
}

pub fn set_id_text(old: u8, new: u8) -> String {
    format!("servo {old} is now servo {new} (saved in the servo)")
}

fn target_json(t: Target) -> Value {
    match t {
        Target::One(id) => json!(id),
        Target::All => json!("all"),
    }
}

pub fn load_json(t: Target, loaded: bool) -> Value {
    json!({ "id": target_json(t), "loaded": loaded })
}

pub fn load_text(t: Target, loaded: bool) -> String {
    let torque = if loaded { "on" } else { "off" };
    match t {
        Target::One(id) => format!("servo {id}: torque {torque}"),
        Target::All => format!("all servos: torque {torque} (broadcast)"),
    }
}

pub fn offset_json(o: &OffsetOutcome) -> Value {
    json!({
        "id": o.id,
        "offset_units": o.offset_units,
        "offset_deg": deg2(offset_units_to_deg(o.offset_units)),
        "saved": o.saved,
    })
}

pub fn offset_text(o: &OffsetOutcome) -> String {
    let base = format!(
        "servo {}: offset {} units ({:.2}°)",
        o.id,
        o.offset_units,
        deg2(offset_units_to_deg(o.offset_units))
    );
    match (o.adjusted, o.saved) {
        (_, true) => format!("{base}, saved"),
        (true, false) => {
            format!("{base}, applied but not saved (add --save to keep it after power-off)")
        }
        (false, false) => base,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reading() -> Reading {
        Reading {
            id: 3,
            pos_units: -5,
            vin_mv: 7400,
            temp_c: 31,
            loaded: true,
            offset_units: -10,
            limit_min_units: 100,
            limit_max_units: 900,
            motor: true,
            motor_speed: -300,
        }
    }

    #[test]
    fn scan_reports() {
        assert_eq!(scan_json(&[1, 2, 3]).to_string(), r#"{"found":[1,2,3]}"#);
        assert_eq!(scan_json(&[]).to_string(), r#"{"found":[]}"#);
        let all: Vec<u8> = (0..=253).collect();
        assert_eq!(scan_text(&[1, 2], &all), "found 2 servos: 1 2");
        assert_eq!(scan_text(&[], &all), "no servo answered on ids 0-253");
        assert_eq!(scan_text(&[], &[4]), "no servo answered on ids 4");
    }

    #[test]
    fn read_report_has_every_field_with_units() {
        let j = read_json(&reading());
        let want = r#"{"id":3,"limit_max_units":900,"limit_min_units":100,"loaded":true,"mode":"motor","motor_speed":-300,"offset_units":-10,"pos_deg":-1.2,"pos_units":-5,"temp_c":31,"vin_mv":7400}"#;
        assert_eq!(j.to_string(), want);
        let t = read_text(&reading());
        assert!(t.contains("position     -5 units (-1.20°)"), "{t}");
        assert!(
            t.contains("limits       100–900 units (24.00–216.00°)"),
            "{t}"
        );
        assert!(t.contains("offset       -10 units (-2.40°)"), "{t}");
        assert!(t.contains("mode         motor, speed -300"), "{t}");
        let servo = Reading {
            motor: false,
            ..reading()
        };
        assert_eq!(read_json(&servo)["mode"], "servo");
    }

    #[test]
    fn other_reports() {
        let p = Position::from_units(500).unwrap();
        assert_eq!(
            move_json(1, p, 1000).to_string(),
            r#"{"id":1,"pos_deg":120.0,"pos_units":500,"time_ms":1000}"#
        );
        assert_eq!(
            move_text(1, p, 1000),
            "servo 1: moving to 500 units (120.00°) in 1000 ms"
        );
        assert_eq!(
            load_json(Target::All, false).to_string(),
            r#"{"id":"all","loaded":false}"#
        );
        assert_eq!(load_text(Target::One(2), true), "servo 2: torque on");
        let o = OffsetOutcome {
            id: 1,
            offset_units: -10,
            adjusted: true,
            saved: false,
        };
        assert!(offset_text(&o)
            .ends_with("applied but not saved (add --save to keep it after power-off)"));
        assert_eq!(
            offset_json(&o).to_string(),
            r#"{"id":1,"offset_deg":-2.4,"offset_units":-10,"saved":false}"#
        );
        assert_eq!(set_id_json(3, 7).to_string(), r#"{"new":7,"old":3}"#);
    }
}
