//! aerograsp: the onboard software of a rotation-aware unmanned aerial manipulator.
//!
//! The `aerograsp` binary (`src/main.rs`) is a thin CLI over this library. Each module owns one
//! concern; see `../shared/DESIGN.md` (and `docs/CONTRACTS.md`) for the wires between them.

pub mod arm;
pub mod config;
pub mod control;
pub mod daemon;
pub mod estimation;
pub mod flightlog;
pub mod frames;
pub mod guidance;
pub mod link;
pub mod mission;
pub mod report;
pub mod servo;
pub mod shutdown;
pub mod vision;
