//! What each `aerograsp servo` command does on the bus, over any `LxBus` port: the reads that
//! make up a servo's state, and the checks that keep `set-id` from renumbering the wrong servo
//! (or every servo at once).

use firmware_bridge::driver::{BusError, LxBus, TimeoutError};
use firmware_bridge::lx::{Position, BROADCAST_ID, MAX_SERVO_ID};
use tokio::io::{AsyncRead, AsyncWrite};

use super::args::Target;
use super::error::ServoError;

/// Everything `servo read` reports about one servo.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reading {
    pub id: u8,
    pub pos_units: i16,
    pub vin_mv: u16,
    pub temp_c: u8,
    pub loaded: bool,
    pub offset_units: i8,
    pub limit_min_units: u16,
    pub limit_max_units: u16,
    pub motor: bool,
    pub motor_speed: i16,
}

/// The offset after `servo offset`, and whether this run saved it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OffsetOutcome {
    pub id: u8,
    pub offset_units: i8,
    pub adjusted: bool,
    pub saved: bool,
}

pub async fn scan<P: AsyncRead + AsyncWrite + Unpin>(
    bus: &mut LxBus<P>,
    ids: &[u8],
) -> Result<Vec<u8>, ServoError> {
    Ok(bus.scan(ids.iter().copied()).await?)
}

pub async fn read<P: AsyncRead + AsyncWrite + Unpin>(
    bus: &mut LxBus<P>,
    id: u8,
) -> Result<Reading, ServoError> {
    let pos_units = bus.read_position(id).await?;
    let vin_mv = bus.read_vin(id).await?;
    let temp_c = bus.read_temp(id).await?;
    let loaded = bus.read_load(id).await?;
    let offset_units = bus.read_offset(id).await?;
    let limits = bus.read_limits(id).await?;
    let mode = bus.read_mode(id).await?;
    Ok(Reading {
        id,
        pos_units,
        vin_mv,
        temp_c,
        loaded,
        offset_units,
        limit_min_units: limits.min_units,
        limit_max_units: limits.max_units,
        motor: mode.motor,
        motor_speed: mode.speed,
    })
}

pub async fn move_to<P: AsyncRead + AsyncWrite + Unpin>(
    bus: &mut LxBus<P>,
    id: u8,
    pos: Position,
    time_ms: u16,
) -> Result<(), ServoError> {
    Ok(bus.move_to(id, pos, time_ms).await?)
}

pub async fn set_load<P: AsyncRead + AsyncWrite + Unpin>(
    bus: &mut LxBus<P>,
    target: Target,
    loaded: bool,
) -> Result<(), ServoError> {
    let id = match target {
        Target::One(id) => id,
        // Every servo acts on a broadcast write; none answers it.
        Target::All => BROADCAST_ID,
    };
    Ok(bus.set_loaded(id, loaded).await?)
}

pub async fn offset<P: AsyncRead + AsyncWrite + Unpin>(
    bus: &mut LxBus<P>,
    id: u8,
    value: Option<i8>,
    save: bool,
) -> Result<OffsetOutcome, ServoError> {
    if let Some(v) = value {
        bus.adjust_offset(id, v).await?;
    }
    if save {
        bus.save_offset(id).await?;
    }
    // Read back, so the report shows what the servo holds rather than what was asked.
    let offset_units = bus.read_offset(id).await?;
    Ok(OffsetOutcome {
        id,
        offset_units,
        adjusted: value.is_some(),
        saved: save,
    })
}

/// Renumbers `old` to `new`, but only when `old` is provably alone on the bus: ID_WRITE is
/// saved in the servo, and a second servo with the same id (or a mistaken `old`) would leave
/// two servos answering as one. `progress` is told before the slow full scan.
pub async fn set_id<P: AsyncRead + AsyncWrite + Unpin>(
    bus: &mut LxBus<P>,
    old: u8,
    new: u8,
    progress: impl FnOnce(&str),
) -> Result<(), ServoError> {
    let refuse = |why: String| Err(ServoError::Refused(format!("set-id refused: {why}")));
    if old == new {
        return refuse(format!("servo {old} already has id {new}"));
    }
    let before = bus.stats();
    let answered = match bus.read_id_broadcast().await {
        Ok(id) => id,
        Err(BusError::Timeout(TimeoutError::NoReply { .. })) => {
            return refuse(
                "no servo answered a broadcast ID_READ (is the bus powered and connected?)".into(),
            )
        }
        Err(e) => return Err(e.into()),
    };
    let after = bus.stats();
    // Several servos answering a broadcast at once garble each other's replies.
    if after.decoder.errors > before.decoder.errors || after.stale_frames > before.stale_frames {
        return refuse(
            "the broadcast ID_READ got garbled or extra replies, so more than one servo seems connected; connect only the servo to renumber".into(),
        );
    }
    if answered != old {
        return refuse(format!(
            "the servo on the bus answers as {answered}, not {old}"
        ));
    }
    progress(&format!(
        "set-id: scanning ids 0-{MAX_SERVO_ID} to make sure servo {old} is alone on the bus"
    ));
    let found = bus.scan(0..=MAX_SERVO_ID).await?;
    if found != [old] {
        let list: Vec<String> = found.iter().map(u8::to_string).collect();
        return refuse(format!(
            "a scan found servos [{}]; set-id needs servo {old} alone on the bus (disconnect the others)",
            list.join(", ")
        ));
    }
    Ok(bus.set_id(old, new).await?)
}
