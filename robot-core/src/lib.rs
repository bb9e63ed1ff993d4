//! robot-core: the pure core of the nursing robot's server.
//!
//! It holds the mechanism model of the 3-UPS + UPR spreader ([`mechanism`]), its workspace
//! analysis ([`workspace`]) and the parameter files that feed them ([`config`]). It knows nothing
//! of HTTP, gRPC, SQL or wire formats, reads no clock and does no I/O: time, when it matters, is an
//! argument, and the same inputs give the same outputs.

pub mod config;
pub mod control;
pub mod duty;
pub mod hardware;
pub mod mechanism;
pub mod plan;
pub mod rng;
pub mod simulation;
pub mod tactile;
pub mod units;
pub mod workspace;

pub use config::{ConfigError, MechanismParams, RobotFile, RobotParams};
pub use mechanism::{Mechanism, MechanismError, Pose};
