//! The arm and the DCS: the paper's 3-DoF arm (two planar joints and a wrist) and the battery on
//! a slider that keeps the CoG centred, on LX-15D bus servos with a GY-53 for the battery's
//! position.
//!
//! Sans-IO parts, tested without a port: `kinematics` (FK/IK), `servo_map` (angles ↔ servo
//! units, the wrist for a target's θ), `cog` (the compensation), `trajectory` (moves the slider
//! can keep up with), `workspace` (the downwash map and the named points' check), `pid`,
//! `controller` (the joint and slider loops), `settings` (the config into the typed model). The
//! async shell `task` owns the serial ports and runs the controller; `cli` is
//! `aerograsp arm ...`.

pub mod cli;
pub mod cog;
pub mod controller;
pub mod kinematics;
pub mod pid;
pub mod servo_map;
pub mod settings;
pub mod task;
pub mod trajectory;
pub mod workspace;

pub use controller::{ArmController, ArmError, ArmFault, ArmStatus, ServoCommand};
pub use kinematics::ArmPoint;
pub use settings::ArmModel;
pub use task::{spawn, ArmHandle};
