//! `nursebot workspace`: runs the workspace analysis on every core, with a progress bar on a
//! terminal, and prints a table or a JSON report.

use super::jsonl::number;
use anyhow::Context;
use robot_core::workspace::{Extent, WorkspaceReport, analyse_workspace};
use robot_core::{Mechanism, RobotParams};
use serde_json::{Value, json};
use std::io::{IsTerminal, Write};
use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, Ordering};

/// Width of the progress bar, characters.
const BAR_WIDTH: usize = 40;

pub fn run(
    mechanism: &Mechanism,
    robot: &RobotParams,
    step_mm: Option<f64>,
    as_json: bool,
) -> anyhow::Result<ExitCode> {
    let step_mm =
        step_mm.unwrap_or_else(|| robot_core::units::file_mm(robot.workspace.default_step_m));
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let draw = std::io::stderr().is_terminal();
    let last_percent = AtomicU64::new(u64::MAX);
    let progress = |done: u64, total: u64| {
        if !draw || total == 0 {
            return;
        }
        let percent = done * 100 / total;
        if last_percent.swap(percent, Ordering::Relaxed) != percent {
            let filled = (percent as usize * BAR_WIDTH) / 100;
            eprint!(
                "\r[{}{}] {percent:>3}% of {total} grid points",
                "#".repeat(filled),
                "-".repeat(BAR_WIDTH - filled)
            );
        }
    };
    let report = analyse_workspace(mechanism, robot, step_mm / 1000.0, threads, &progress);
    if draw {
        eprint!("\r{}\r", " ".repeat(BAR_WIDTH + 40));
    }
    let report = report.map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut out = std::io::stdout().lock();
    if as_json {
        serde_json::to_writer_pretty(&mut out, &report_json(&report, robot))
            .context("cannot write standard output")?;
        writeln!(out).context("cannot write standard output")?;
    } else {
        write!(out, "{}", table(&report, robot, threads))
            .context("cannot write standard output")?;
    }
    Ok(ExitCode::SUCCESS)
}

fn extent_json(e: &Option<Extent>) -> Value {
    match e {
        Some(e) => json!({"min_m": e.min_m, "max_m": e.max_m}),
        None => Value::Null,
    }
}

pub(crate) fn report_json(r: &WorkspaceReport, robot: &RobotParams) -> Value {
    let sagittal: Vec<Value> = r
        .sagittal
        .iter()
        .map(|s| {
            json!({
                "body_angle_deg": s.body_angle_rad.to_degrees(),
                "pitch_deg": s.pitch_rad.to_degrees(),
                "points": s.points,
                "area_m2": s.area_m2,
                "x": extent_json(&s.x),
                "z": extent_json(&s.z),
                "condition_max": number(s.condition_max),
                "holding_force_max_n": s.holding_force_max_n,
            })
        })
        .collect();
    let p = &r.position;
    let cylinder = p.cylinder.map_or(Value::Null, |c| {
        json!({
            "diameter_m": c.diameter_m,
            "height_m": c.height_m(),
            "centre_x_m": c.centre_x_m,
            "centre_y_m": c.centre_y_m,
            "z": extent_json(&Some(c.z)),
            "volume_m3": c.volume_m3(),
        })
    });
    let s = &r.system;
    let angles: Vec<Value> = s
        .angles
        .iter()
        .map(|a| {
            json!({
                "body_angle_deg": a.body_angle_rad.to_degrees(),
                "pitch_deg": a.pitch_rad.to_degrees(),
                "spreader_alone_covers": a.spreader_alone,
                "system_covers": a.system,
                "system_x": extent_json(&a.system_x),
                "system_z": extent_json(&a.system_z),
            })
        })
        .collect();
    json!({
        "step_mm": r.step_m * 1000.0,
        "holding_force_payload_kg": robot.patient.weight_max_kg,
        "sagittal": sagittal,
        "position": {
            "pitch_deg": 0.0,
            "points": p.points,
            "volume_m3": p.volume_m3,
            "x": extent_json(&p.x),
            "y": extent_json(&p.y),
            "z": extent_json(&p.z),
            "inscribed_cylinder": cylinder,
            "paper_cylinder": {
                "diameter_m": robot.workspace.paper_cylinder_diameter_m,
                "height_m": robot.workspace.paper_cylinder_height_m,
            },
        },
        "system": {
            "required_horizontal_m": s.required_horizontal_m,
            "required_vertical_m": s.required_vertical_m,
            "slide_travel_m": s.slide_travel_m,
            "lift_travel_m": s.lift_travel_m,
            "covers_all": s.covers_all(),
            "spreader_alone_covers_all": s.spreader_alone_covers_all(),
            "angles": angles,
        },
    })
}

fn mm(e: &Option<Extent>) -> String {
    match e {
        Some(e) => format!("{:>5.0}..{:<5.0}", e.min_m * 1000.0, e.max_m * 1000.0),
        None => format!("{:^12}", "none"),
    }
}

fn yes(b: bool) -> &'static str {
    if b { "yes" } else { "no" }
}

fn table(r: &WorkspaceReport, robot: &RobotParams, threads: usize) -> String {
    use std::fmt::Write as _;
    let mut t = String::new();
    let c = &robot.comfort;
    let _ = writeln!(
        t,
        "Workspace of the 3-UPS + UPR spreader: grid {} mm, {threads} threads",
        r.step_m * 1000.0
    );
    let _ = writeln!(t);
    let _ = writeln!(
        t,
        "Sagittal region (yaw 0) at each body angle of the comfort band {}°–{}°:",
        robot_core::units::file_deg(c.body_angle_min_rad),
        robot_core::units::file_deg(c.body_angle_max_rad)
    );
    let _ = writeln!(
        t,
        "  body°  pitch°  points  area m²   x mm          z mm          cond max  hold max N ({} kg)",
        robot.patient.weight_max_kg
    );
    for s in &r.sagittal {
        let _ = writeln!(
            t,
            "  {:>5.1}  {:>6.1}  {:>6}  {:>7.4}   {}  {}  {:>8.2}  {:>10.0}",
            s.body_angle_rad.to_degrees(),
            s.pitch_rad.to_degrees(),
            s.points,
            s.area_m2,
            mm(&s.x),
            mm(&s.z),
            s.condition_max,
            s.holding_force_max_n
        );
    }
    let p = &r.position;
    let _ = writeln!(t);
    let _ = writeln!(
        t,
        "Position workspace of the platform centre (pitch 0, yaw free):"
    );
    let _ = writeln!(t, "  points {}, volume {:.4} m³", p.points, p.volume_m3);
    let _ = writeln!(
        t,
        "  x {} mm, y {} mm, z {} mm",
        mm(&p.x).trim(),
        mm(&p.y).trim(),
        mm(&p.z).trim()
    );
    match p.cylinder {
        Some(cy) => {
            let _ = writeln!(
                t,
                "  largest inscribed upright cylinder: diameter {:.0} mm × height {:.0} mm, axis at x {:.0} mm, y {:.0} mm, z {:.0}..{:.0} mm",
                cy.diameter_m * 1000.0,
                cy.height_m() * 1000.0,
                cy.centre_x_m * 1000.0,
                cy.centre_y_m * 1000.0,
                cy.z.min_m * 1000.0,
                cy.z.max_m * 1000.0
            );
        }
        None => {
            let _ = writeln!(t, "  no upright cylinder fits");
        }
    }
    let _ = writeln!(
        t,
        "  (the paper's prototype: {:.0} mm × {:.0} mm)",
        robot_core::units::file_mm(robot.workspace.paper_cylinder_diameter_m),
        robot_core::units::file_mm(robot.workspace.paper_cylinder_height_m)
    );
    let s = &r.system;
    let _ = writeln!(t);
    let _ = writeln!(
        t,
        "System workspace (spreader + slide 0–{:.0} mm + lift 0–{:.0} mm) against the minimum trajectory range {:.0} mm × {:.0} mm:",
        s.slide_travel_m * 1000.0,
        s.lift_travel_m * 1000.0,
        s.required_horizontal_m * 1000.0,
        s.required_vertical_m * 1000.0
    );
    let _ = writeln!(
        t,
        "  body°  spreader alone  system  system x mm   system z mm"
    );
    for a in &s.angles {
        let _ = writeln!(
            t,
            "  {:>5.1}  {:<14}  {:<6}  {}  {}",
            a.body_angle_rad.to_degrees(),
            yes(a.spreader_alone),
            yes(a.system),
            mm(&a.system_x),
            mm(&a.system_z)
        );
    }
    let _ = writeln!(t);
    let verdict = match (s.covers_all(), s.spreader_alone_covers_all()) {
        (true, true) => "covered at every body angle of the band, by the spreader alone",
        (true, false) => {
            "covered at every body angle of the band by the system; the spreader alone does not cover it, so the slide and the lift are needed"
        }
        (false, _) => "NOT covered at every body angle of the band",
    };
    let _ = writeln!(t, "Minimum trajectory range: {verdict}.");
    t
}
