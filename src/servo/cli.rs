//! The `aerograsp servo` command line: clap's arguments, checking them all before the port is
//! opened, one current-thread runtime for the bus, and the exit status (0 done, 1 an error
//! printed as one line, 2 a usage error from clap).

use std::process::ExitCode;
use std::time::Duration;

use firmware_bridge::driver::{open_lx_port, BusConfig, Echo, LxBus};
use firmware_bridge::lx::Position;
use serde_json::Value;

use super::args::{self, Target};
use super::commands;
use super::error::ServoError;
use super::report;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EchoArg {
    /// A bare single-wire UART that hears its own bytes: wait for each request's echo.
    Expect,
    /// An adapter that does not echo (or when unsure): do not wait for it.
    Ignore,
}

#[derive(Debug, Clone, clap::Args)]
pub struct ServoArgs {
    /// Serial port of the servo bus (115200 8N1), e.g. /dev/ttyUSB0.
    #[arg(long, value_name = "PATH")]
    pub port: String,
    /// Whether the wiring echoes our own bytes back.
    #[arg(long, value_enum, default_value_t = EchoArg::Ignore, global = true)]
    pub echo: EchoArg,
    /// How long each try waits for a reply.
    #[arg(long, value_name = "N", default_value_t = 20, global = true,
          value_parser = clap::value_parser!(u64).range(1..=5000))]
    pub timeout_ms: u64,
    /// Tries per request before a servo counts as silent.
    #[arg(long, value_name = "N", default_value_t = 3, global = true,
          value_parser = clap::value_parser!(u32).range(1..=20))]
    pub tries: u32,
    /// Print one JSON object instead of text.
    #[arg(long, global = true)]
    pub json: bool,
    #[command(subcommand)]
    pub command: ServoCommand,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum ServoCommand {
    /// List the ids that answer (silent ids are absent).
    Scan {
        /// Ids to try: A-B, or a list such as 1-3,7.
        #[arg(long, value_name = "A-B", default_value = "0-253")]
        ids: String,
    },
    /// A servo's position, voltage, temperature, torque, offset, limits and mode.
    Read {
        #[arg(value_name = "ID", allow_negative_numbers = true)]
        id: String,
    },
    /// Move a servo to POS (0–1000 units, 0.24°/unit, 500 = centre).
    Move {
        #[arg(value_name = "ID", allow_negative_numbers = true)]
        id: String,
        #[arg(value_name = "POS", allow_negative_numbers = true)]
        pos: String,
        /// Time to get there, 0–30000 ms.
        #[arg(
            long,
            value_name = "MS",
            default_value = "1000",
            allow_negative_numbers = true
        )]
        time: String,
    },
    /// Renumber a servo (saved in it). Refused unless it is alone on the bus.
    SetId {
        #[arg(value_name = "OLD", allow_negative_numbers = true)]
        old: String,
        #[arg(value_name = "NEW", allow_negative_numbers = true)]
        new: String,
    },
    /// Torque on, for one servo or all.
    Load {
        #[arg(value_name = "ID|all", allow_negative_numbers = true)]
        target: String,
    },
    /// Torque off, for one servo or all.
    Unload {
        #[arg(value_name = "ID|all", allow_negative_numbers = true)]
        target: String,
    },
    /// Read the angle offset; with VALUE (−125–125 units, ±30°) apply it; --save keeps it.
    Offset {
        #[arg(value_name = "ID", allow_negative_numbers = true)]
        id: String,
        #[arg(value_name = "VALUE", allow_negative_numbers = true)]
        value: Option<String>,
        /// Save the offset in the servo so it survives power-off.
        #[arg(long)]
        save: bool,
    },
}

/// A command with every argument checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    Scan {
        ids: Vec<u8>,
    },
    Read {
        id: u8,
    },
    Move {
        id: u8,
        pos: Position,
        time_ms: u16,
    },
    SetId {
        old: u8,
        new: u8,
    },
    Load {
        target: Target,
        loaded: bool,
    },
    Offset {
        id: u8,
        value: Option<i8>,
        save: bool,
    },
}

/// Checks the arguments; nothing is opened or sent.
pub fn action_of(cmd: &ServoCommand) -> Result<Action, ServoError> {
    Ok(match cmd {
        ServoCommand::Scan { ids } => Action::Scan {
            ids: args::parse_id_ranges(ids)?,
        },
        ServoCommand::Read { id } => Action::Read {
            id: args::parse_id(id)?,
        },
        ServoCommand::Move { id, pos, time } => Action::Move {
            id: args::parse_id(id)?,
            pos: args::parse_position(pos)?,
            time_ms: args::parse_time_ms(time)?,
        },
        ServoCommand::SetId { old, new } => Action::SetId {
            old: args::parse_id(old)?,
            new: args::parse_id(new)?,
        },
        ServoCommand::Load { target } => Action::Load {
            target: args::parse_target(target)?,
            loaded: true,
        },
        ServoCommand::Unload { target } => Action::Load {
            target: args::parse_target(target)?,
            loaded: false,
        },
        ServoCommand::Offset { id, value, save } => Action::Offset {
            id: args::parse_id(id)?,
            value: value.as_deref().map(args::parse_offset).transpose()?,
            save: *save,
        },
    })
}

pub fn bus_config(args: &ServoArgs) -> BusConfig {
    BusConfig {
        timeout: Duration::from_millis(args.timeout_ms),
        tries: args.tries,
        echo: match args.echo {
            EchoArg::Expect => Echo::Expect,
            EchoArg::Ignore => Echo::Ignore,
        },
    }
}

pub fn run(args: ServoArgs) -> ExitCode {
    match run_inner(&args) {
        Ok(out) => {
            println!("{out}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("aerograsp servo: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run_inner(args: &ServoArgs) -> Result<String, ServoError> {
    let action = action_of(&args.command)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(ServoError::Runtime)?;
    rt.block_on(async {
        let port = open_lx_port(&args.port).map_err(ServoError::Open)?;
        let mut bus = LxBus::new(port, bus_config(args));
        let (json, text) = execute(&mut bus, &action).await?;
        Ok(if args.json { json.to_string() } else { text })
    })
}

async fn execute<P>(bus: &mut LxBus<P>, action: &Action) -> Result<(Value, String), ServoError>
where
    P: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
{
    Ok(match action {
        Action::Scan { ids } => {
            let found = commands::scan(bus, ids).await?;
            (report::scan_json(&found), report::scan_text(&found, ids))
        }
        Action::Read { id } => {
            let r = commands::read(bus, *id).await?;
            (report::read_json(&r), report::read_text(&r))
        }
        Action::Move { id, pos, time_ms } => {
            commands::move_to(bus, *id, *pos, *time_ms).await?;
            (
                report::move_json(*id, *pos, *time_ms),
                report::move_text(*id, *pos, *time_ms),
            )
        }
        Action::SetId { old, new } => {
            commands::set_id(bus, *old, *new, |note| eprintln!("{note}")).await?;
            (
                report::set_id_json(*old, *new),
                report::set_id_text(*old, *new),
            )
        }
        Action::Load { target, loaded } => {
            commands::set_load(bus, *target, *loaded).await?;
            (
                report::load_json(*target, *loaded),
                report::load_text(*target, *loaded),
            )
        }
        Action::Offset { id, value, save } => {
            let o = commands::offset(bus, *id, *value, *save).await?;
            (report::offset_json(&o), report::offset_text(&o))
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Top {
        #[command(flatten)]
        servo: ServoArgs,
    }

    fn parse(argv: &[&str]) -> Result<ServoArgs, clap::Error> {
        let mut full = vec!["servo"];
        full.extend_from_slice(argv);
        Top::try_parse_from(full).map(|t| t.servo)
    }

    fn action(argv: &[&str]) -> Result<Action, String> {
        let a = parse(argv).map_err(|e| e.to_string())?;
        action_of(&a.command).map_err(|e| e.to_string())
    }

    #[test]
    fn defaults_and_global_flags() {
        let a = parse(&["--port", "/dev/x", "read", "1"]).unwrap();
        let cfg = bus_config(&a);
        assert_eq!(
            (cfg.timeout, cfg.tries, cfg.echo),
            (Duration::from_millis(20), 3, Echo::Ignore)
        );
        assert!(!a.json);
        let a = parse(&[
            "--port", "/dev/x", "read", "1", "--json", "--echo", "expect",
        ])
        .unwrap();
        assert!(a.json);
        assert_eq!(bus_config(&a).echo, Echo::Expect);
        assert!(parse(&["--port", "/dev/x", "--tries", "0", "read", "1"]).is_err());
        assert!(parse(&["read", "1"]).is_err(), "--port is required");
    }

    #[test]
    fn actions_are_checked_before_anything_is_opened() {
        let p = |u| Position::from_units(u).unwrap();
        assert_eq!(
            action(&["--port", "x", "move", "2", "700", "--time", "500"]),
            Ok(Action::Move {
                id: 2,
                pos: p(700),
                time_ms: 500
            })
        );
        assert_eq!(
            action(&["--port", "x", "move", "2", "700"]),
            Ok(Action::Move {
                id: 2,
                pos: p(700),
                time_ms: 1000
            })
        );
        assert_eq!(
            action(&["--port", "x", "move", "2", "1001"]),
            Err("position '1001' is out of range: must be 0–1000 units (0–240°)".into())
        );
        assert_eq!(
            action(&["--port", "x", "read", "254"]),
            Err("bad servo id '254': must be 0–253".into())
        );
        assert_eq!(
            action(&["--port", "x", "move", "-1", "-5"]),
            Err("bad servo id '-1': must be 0–253".into())
        );
        assert_eq!(
            action(&["--port", "x", "set-id", "1", "300"]),
            Err("bad servo id '300': must be 0–253".into())
        );
        assert_eq!(
            action(&["--port", "x", "offset", "1", "-10", "--save"]),
            Ok(Action::Offset {
                id: 1,
                value: Some(-10),
                save: true
            })
        );
        assert_eq!(
            action(&["--port", "x", "unload", "all"]),
            Ok(Action::Load {
                target: Target::All,
                loaded: false
            })
        );
        let scan = action(&["--port", "x", "scan"]).unwrap();
        assert_eq!(
            scan,
            Action::Scan {
                ids: (0..=253).collect()
            }
        );
    }
}
