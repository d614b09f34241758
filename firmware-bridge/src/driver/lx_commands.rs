//! The typed commands of [`LxBus`]: one method per thing a caller does to a servo, with units in
//! the names, built on `request`/`query`. Arguments are range-checked by `lx::Request` before
//! anything is sent, so an out-of-range value is a [`BusError::Command`] and the wire stays quiet.

use tokio::io::{AsyncRead, AsyncWrite};

use super::lx_bus::{unreachable_reply, BusError, LxBus};
use crate::lx::{Cmd, CommandError, MotorMode, Position, Reply, Request, TimeoutError};
use crate::lx::{BROADCAST_ID, MAX_SERVO_ID};

/// A servo's angle limits, in position units (0..=1000; default 0 and 1000).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AngleLimits {
    pub min_units: u16,
    pub max_units: u16,
}

/// What OR_MOTOR_MODE_READ reports: the mode, and the speed last set (which the servo keeps,
/// and may report non-zero, in servo mode too).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModeReading {
    pub motor: bool,
    /// −1000..=1000; the sign is the direction.
    pub speed: i16,
}

impl<P: AsyncRead + AsyncWrite + Unpin> LxBus<P> {
    /// Moves servo `id` to `pos`, arriving after `time_ms`.
    pub async fn move_to(&mut self, id: u8, pos: Position, time_ms: u16) -> Result<(), BusError> {
        self.request(id, Request::MoveTimeWrite { pos, time_ms })
            .await
            .map(|_| ())
    }

    /// Stops servo `id` where it is (MOVE_STOP).
    pub async fn stop(&mut self, id: u8) -> Result<(), BusError> {
        self.request(id, Request::MoveStop).await.map(|_| ())
    }

    /// The position of servo `id` in signed units (0.24°/unit; see `lx::units` to convert).
    pub async fn read_position(&mut self, id: u8) -> Result<i16, BusError> {
        match self.query(id, Request::PosRead).await? {
            Reply::Pos { pos_units } => Ok(pos_units),
            _ => unreachable_reply(id, Cmd::PosRead),
        }
    }

    /// The supply voltage at servo `id`, in mV.
    pub async fn read_vin(&mut self, id: u8) -> Result<u16, BusError> {
        match self.query(id, Request::VinRead).await? {
            Reply::Vin { vin_mv } => Ok(vin_mv),
            _ => unreachable_reply(id, Cmd::VinRead),
        }
    }

    /// The temperature of servo `id`, in °C.
    pub async fn read_temp(&mut self, id: u8) -> Result<u8, BusError> {
        match self.query(id, Request::TempRead).await? {
            Reply::Temp { temp_c } => Ok(temp_c),
            _ => unreachable_reply(id, Cmd::TempRead),
        }
    }

    /// Torque on (`true`) or off for servo `id` (or every servo, with broadcast). Not saved.
    pub async fn set_loaded(&mut self, id: u8, loaded: bool) -> Result<(), BusError> {
        self.request(id, Request::LoadOrUnloadWrite { loaded })
            .await
            .map(|_| ())
    }

    /// Whether servo `id` holds torque.
    pub async fn read_load(&mut self, id: u8) -> Result<bool, BusError> {
        match self.query(id, Request::LoadOrUnloadRead).await? {
            Reply::LoadOrUnload { loaded } => Ok(loaded),
            _ => unreachable_reply(id, Cmd::LoadOrUnloadRead),
        }
    }

    /// Continuous rotation at `speed` (−1000..=1000, sign = direction). Not saved; an
    /// out-of-range speed is refused before anything is sent.
    pub async fn set_motor_speed(&mut self, id: u8, speed: i16) -> Result<(), BusError> {
        let mode = MotorMode::Motor { speed };
        self.request(id, Request::MotorModeWrite { mode })
            .await
            .map(|_| ())
    }

    /// Back to position (servo) mode.
    pub async fn set_servo_mode(&mut self, id: u8) -> Result<(), BusError> {
        let mode = MotorMode::Servo;
        self.request(id, Request::MotorModeWrite { mode })
            .await
            .map(|_| ())
    }

    /// Servo or motor mode, and the speed last set.
    pub async fn read_mode(&mut self, id: u8) -> Result<ModeReading, BusError> {
        match self.query(id, Request::MotorModeRead).await? {
            Reply::MotorMode { motor, speed, .. } => Ok(ModeReading { motor, speed }),
            _ => unreachable_reply(id, Cmd::MotorModeRead),
        }
    }

    /// The angle offset in use, −125..=125 units (±30°).
    pub async fn read_offset(&mut self, id: u8) -> Result<i8, BusError> {
        match self.query(id, Request::AngleOffsetRead).await? {
            Reply::AngleOffset { offset_units } => Ok(offset_units),
            _ => unreachable_reply(id, Cmd::AngleOffsetRead),
        }
    }

    /// Applies an angle offset (−125..=125 units) now; it is lost at power-down unless
    /// [`LxBus::save_offset`] follows.
    pub async fn adjust_offset(&mut self, id: u8, offset_units: i8) -> Result<(), BusError> {
        self.request(id, Request::AngleOffsetAdjust { offset_units })
            .await
            .map(|_| ())
    }

    /// Saves the offset in use so it survives power-down.
    pub async fn save_offset(&mut self, id: u8) -> Result<(), BusError> {
        self.request(id, Request::AngleOffsetWrite)
            .await
            .map(|_| ())
    }

    /// The angle limits, in units.
    pub async fn read_limits(&mut self, id: u8) -> Result<AngleLimits, BusError> {
        match self.query(id, Request::AngleLimitRead).await? {
            Reply::AngleLimit {
                min_units,
                max_units,
            } => Ok(AngleLimits {
                min_units,
                max_units,
            }),
            _ => unreachable_reply(id, Cmd::AngleLimitRead),
        }
    }

    /// The ids among `ids` that answer ID_READ. A silent id is absent, not an error; a bus that
    /// shows no echo at all, or a port that fails, is.
    pub async fn scan(&mut self, ids: impl IntoIterator<Item = u8>) -> Result<Vec<u8>, BusError> {
        let mut found = Vec::new();
        for id in ids {
            match self.query(id, Request::IdRead).await {
                Ok(_) => found.push(id),
                Err(BusError::Timeout(TimeoutError::NoReply { .. })) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(found)
    }

    /// Renumbers servo `old` to `new` (saved in the servo) and checks that `new` answers with it.
    /// Refuses broadcast, which would renumber every servo on the bus.
    pub async fn set_id(&mut self, old: u8, new: u8) -> Result<(), BusError> {
        if old > MAX_SERVO_ID {
            return Err(BusError::Command {
                id: old,
                source: CommandError::NotAllowed {
                    cmd: Cmd::IdWrite,
                    id: old,
                    why: "set_id needs the id of one servo, and broadcast would renumber every servo on the bus",
                },
            });
        }
        self.request(old, Request::IdWrite { new_id: new }).await?;
        match self.query(new, Request::IdRead).await? {
            Reply::Id { id } if id == new => Ok(()),
            Reply::Id { id } => Err(BusError::IdNotChanged { old, new, got: id }),
            _ => unreachable_reply(new, Cmd::IdRead),
        }
    }

    /// ID_READ to broadcast: the id of the one servo on the bus. Only meaningful with a single
    /// servo connected; several would answer at once and collide.
    pub async fn read_id_broadcast(&mut self) -> Result<u8, BusError> {
        match self.query(BROADCAST_ID, Request::IdRead).await? {
            Reply::Id { id } => Ok(id),
            _ => unreachable_reply(BROADCAST_ID, Cmd::IdRead),
        }
    }
}
