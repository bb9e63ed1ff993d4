//! The bodies of the fuzz targets in `fuzz/`, here so that the regression test replaying their
//! crashing inputs (`server/tests/fuzz_regressions.rs`) runs the very same code on stable Rust.
//!
//! Each function takes arbitrary bytes and must return, never panic, hang or allocate without
//! bound; what it returns is not the point.

use robot_core::plan::{Patient, Planner, Surface, SurfaceKind, TransferRequest};
use robot_core::{Mechanism, MechanismParams, RobotParams};
use std::sync::OnceLock;

/// A target's body.
pub type Target = fn(&[u8]);

/// The targets, by the name of their file in `fuzz/fuzz_targets/` and `fuzz/regressions/`.
pub const TARGETS: [(&str, Target); 4] = [
    ("config", config),
    ("cli_jsonl", cli_jsonl),
    ("grpc_command", grpc_command),
    ("rest_input", rest_input),
];

fn shipped_planner() -> &'static Planner {
    static PLANNER: OnceLock<Planner> = OnceLock::new();
    PLANNER.get_or_init(|| Planner::new(MechanismParams::shipped(), RobotParams::shipped()))
}

fn shipped_mechanism() -> &'static Mechanism {
    shipped_planner().mechanism()
}

/// The first byte chooses, the rest is the input.
fn split(data: &[u8]) -> (u8, &[u8]) {
    match data.split_first() {
        Some((&which, rest)) => (which, rest),
        None => (0, &[]),
    }
}

/// A parameter file: an even first byte reads the rest as `mechanism.toml`, an odd one as
/// `robot.toml`. A file that validates is then used as the server would use it at start: the
/// mechanism analysed at home, and one middle-of-the-range transfer planned with it.
pub fn config(data: &[u8]) {
    let (which, rest) = split(data);
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    let (mechanism, robot) = if which % 2 == 0 {
        match MechanismParams::from_toml(text) {
            Ok(m) => (m, RobotParams::shipped()),
            Err(_) => return,
        }
    } else {
        match RobotParams::from_toml(text) {
            Ok(r) => (MechanismParams::shipped(), r),
            Err(_) => return,
        }
    };
    let planner = Planner::new(mechanism, robot);
    let m = planner.mechanism();
    let _ = m.analyse(&m.home());
    let r = planner.robot();
    let p = &r.patient;
    let Ok(patient) = Patient::new(
        (robot_core::units::file_mm(p.height_min_m) + robot_core::units::file_mm(p.height_max_m))
            / 2.0,
        (p.weight_min_kg + p.weight_max_kg) / 2.0,
        r,
    ) else {
        return;
    };
    let (Ok(from), Ok(to)) = (
        Surface::new(SurfaceKind::Chair, None, r, "from"),
        Surface::new(SurfaceKind::Bed, None, r, "to"),
    ) else {
        return;
    };
    if let Ok(request) = TransferRequest::new(patient, from, to, None, r) {
        let _ = planner.plan(&request, &planner.parked());
    }
}

/// JSON lines: an even first byte answers the rest as `nursebot pose` would, an odd one as
/// `nursebot fk`.
pub fn cli_jsonl(data: &[u8]) {
    use crate::cli::fuzzing::{Tool, answer_lines};
    let (which, rest) = split(data);
    let tool = if which % 2 == 0 { Tool::Pose } else { Tool::Fk };
    let _ = answer_lines(tool, shipped_mechanism(), rest);
}

/// A gRPC request message (the first byte picks which) decoded from the rest and converted.
pub fn grpc_command(data: &[u8]) {
    let (which, rest) = split(data);
    let _ = crate::grpc::fuzzing::command(shipped_planner(), which, rest);
}

/// A REST request body or query string (the first byte picks which) read and checked.
pub fn rest_input(data: &[u8]) {
    let (which, rest) = split(data);
    let _ = crate::rest::fuzzing::request(shipped_planner().robot(), which, rest);
}
