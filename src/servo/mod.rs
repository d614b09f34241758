//! `aerograsp servo ...`: bench tools for the LX-15D bus servos (scan the bus, read a servo's
//! state, move it, renumber it, torque on/off, angle offset), over `firmware_bridge::driver::LxBus`.
//!
//! The command line is a thin shell (`cli`); arguments are checked by plain functions before
//! the port is opened (`args`), the bus work is in `commands`, the text and JSON output in
//! `report`, and every failure is one line naming what was wrong (`error`).

mod args;
pub mod cli;
mod commands;
mod error;
mod report;
