//! `nursebot simulate`: one whole transfer on the simulated robot in simulated time, with a
//! readable report or one JSON object, and optionally every tick's telemetry as CSV.

use super::jsonl::number;
use anyhow::Context;
use robot_core::control::TelemetrySample;
use robot_core::hardware::sim::InjectedFault;
use robot_core::hardware::world::PersonDraw;
use robot_core::plan::{PlanError, Surface, SurfaceKind, TransferRequest};
use robot_core::simulation::{Outcome, Simulation, SimulationReport, SimulationSpec};
use robot_core::units;
use robot_core::{MechanismParams, RobotParams};
use serde_json::{Value, json};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// What the command line asked for.
#[derive(Debug, Clone, clap::Args)]
pub struct SimulateArgs {
    /// Patient height, mm (the robot file's range, 1500–1880 by default).
    #[arg(long, value_name = "H")]
    pub height_mm: f64,
    /// Patient weight, kg (50–90 by default).
    #[arg(long, value_name = "W")]
    pub weight_kg: f64,
    /// Where the patient sits: chair, wheelchair, bed, sofa or commode, with an optional seat
    /// height in mm (e.g. `wheelchair:480`).
    #[arg(long, value_name = "KIND[:SEAT_MM]", default_value = "chair")]
    pub from: String,
    /// Where the patient goes, as --from.
    #[arg(long, value_name = "KIND[:SEAT_MM]", default_value = "bed")]
    pub to: String,
    /// Distance between the two surfaces, m (the robot file's default without it).
    #[arg(long, value_name = "D")]
    pub distance_m: Option<f64>,
    /// Noise seed: the same seed gives the same report.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    /// A fault to inject: rod-stall:I@T, overload:I@T, encoder-dropout:I@T, pressure-dropout@T,
    /// vision-lost@T, obstacle@T or estop@T (rod I of 1-4, T seconds of simulated time).
    #[arg(long = "fault", value_name = "SPEC")]
    pub faults: Vec<String>,
    /// Control loop rate, Hz (the robot file's control.rate_hz without it).
    #[arg(long, value_name = "R")]
    pub rate_hz: Option<f64>,
    /// Write every tick's telemetry to this CSV file.
    #[arg(long, value_name = "FILE.csv")]
    pub telemetry: Option<PathBuf>,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Whether the simulated person differs from the one entered (drawn from the seed: weight
    /// within ±10%, sling contact height within ±30 mm, centre of mass off by a few cm); the
    /// report gives the draws. `on` or `off`.
    #[arg(
        long,
        value_name = "on|off",
        default_value = "on",
        action = clap::ArgAction::Set,
        value_parser = clap::builder::BoolishValueParser::new()
    )]
    pub patient_variation: bool,
}

/// A refused input: names the flag and its limit.
fn refuse(flag: &str, why: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("refused: --{flag}: {why}")
}

fn plan_error(e: PlanError) -> anyhow::Error {
    match e {
        PlanError::InvalidInput {
            field,
            value,
            limit,
        } => refuse(
            &field.replace('_', "-"),
            format!("{value} is out of range: {limit}"),
        ),
        other => anyhow::anyhow!("refused: {other}"),
    }
}

fn surface(flag: &str, spec: &str, robot: &RobotParams) -> anyhow::Result<Surface> {
    let (kind, seat) = match spec.split_once(':') {
        Some((k, s)) => (k, Some(s)),
        None => (spec, None),
    };
    let kind = SurfaceKind::parse(kind).ok_or_else(|| {
        let kinds: Vec<&str> = SurfaceKind::ALL.iter().map(|k| k.name()).collect();
        refuse(
            flag,
            format!(
                "unknown surface `{kind}`; expected one of {}",
                kinds.join(", ")
            ),
        )
    })?;
    let seat_mm = match seat {
        None => None,
        Some(s) => Some(
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    refuse(
                        flag,
                        format!("seat height `{s}` must be a number of millimetres"),
                    )
                })?,
        ),
    };
    Surface::new(kind, seat_mm, robot, flag).map_err(plan_error)
}

/// Builds the simulation's input from the arguments, refusing bad input by flag.
pub fn spec(args: &SimulateArgs, robot: &RobotParams) -> anyhow::Result<SimulationSpec> {
    let patient = robot_core::plan::Patient::new(args.height_mm, args.weight_kg, robot)
        .map_err(plan_error)?;
    let source = surface("from", &args.from, robot)?;
    let destination = surface("to", &args.to, robot)?;
    let request = TransferRequest::new(patient, source, destination, args.distance_m, robot)
        .map_err(plan_error)?;
    let faults = args
        .faults
        .iter()
        .map(|f| InjectedFault::parse(f).map_err(|e| refuse("fault", e)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let rate_hz = args.rate_hz.unwrap_or(robot.control.rate_hz);
    let (lo, hi) = robot_core::config::RATE_RANGE_HZ;
    if !(rate_hz >= lo && rate_hz <= hi) {
        return Err(refuse(
            "rate-hz",
            format!("{rate_hz} is out of range: must be {lo}–{hi} Hz"),
        ));
    }
    Ok(SimulationSpec {
        request,
        seed: args.seed,
        faults,
        rate_hz,
        person: if args.patient_variation {
            PersonDraw::for_seed(args.seed)
        } else {
            PersonDraw::as_entered()
        },
    })
}

/// Runs the command; the exit code is 0 when the simulation ran (completed, held or aborted)
/// and 1 when the transfer was refused or did not finish.
pub fn run(
    mechanism: &MechanismParams,
    robot: &RobotParams,
    args: &SimulateArgs,
) -> anyhow::Result<ExitCode> {
    let spec = spec(args, robot)?;
    let started = std::time::Instant::now();
    let report = match Simulation::new(mechanism, robot, spec.clone()) {
        Err(refused) => *refused,
        Ok(mut sim) => {
            let writer = match (&args.telemetry, sim.take_telemetry()) {
                (Some(path), Some(rx)) => Some(spawn_csv_writer(path, rx)?),
                _ => None,
            };
            let report = sim.run();
            if let Some(w) = writer {
                w.join()
                    .map_err(|_| anyhow::anyhow!("the telemetry writer stopped"))??;
            }
            report
        }
    };
    let wall_time_s = started.elapsed().as_secs_f64();
    let mut out = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut out, &report_json(&report, &spec, wall_time_s))
            .context("cannot write standard output")?;
        writeln!(out).context("cannot write standard output")?;
    } else {
        write!(out, "{}", readable(&report, &spec, wall_time_s))
            .context("cannot write standard output")?;
    }
    Ok(match report.outcome {
        Outcome::Completed | Outcome::Held | Outcome::Aborted => ExitCode::SUCCESS,
        Outcome::Refused | Outcome::Incomplete => ExitCode::from(super::EXIT_LINE_FAILED),
    })
}

/// The CSV header of the telemetry file.
pub const CSV_HEADER: &str = "tick,robot_time_s,phase,stage,survey_stage,rod1_m,rod2_m,rod3_m,rod4_m,force1_n,force2_n,force3_n,force4_n,cmd1_m,cmd2_m,cmd3_m,cmd4_m,chassis_m,slewing_deg,slide_m,lift_m,body_angle_deg,pressure_peak_kpa,pressure_mean_kpa";

/// One telemetry sample as a CSV row.
pub fn csv_row(s: &TelemetrySample, out: &mut impl Write) -> std::io::Result<()> {
    write!(
        out,
        "{},{:.3},{},{},{}",
        s.tick,
        s.t_s,
        s.phase.name(),
        s.stage.map_or("", |x| x.name()),
        s.survey.map_or("", |x| x.name())
    )?;
    for v in s
        .rod_lengths_m
        .iter()
        .chain(&s.rod_forces_n)
        .chain(&s.rod_commands_m)
    {
        write!(out, ",{v:.6}")?;
    }
    writeln!(
        out,
        ",{:.6},{:.4},{:.6},{:.6},{:.4},{:.3},{:.3}",
        s.axes.chassis_m,
        s.axes.slew_rad.to_degrees(),
        s.axes.slide_m,
        s.axes.lift_m,
        s.body_angle_rad.to_degrees(),
        s.pressure_peak_kpa,
        s.pressure_mean_kpa
    )
}

fn spawn_csv_writer(
    path: &Path,
    rx: std::sync::mpsc::Receiver<TelemetrySample>,
) -> anyhow::Result<std::thread::JoinHandle<anyhow::Result<()>>> {
    let file = std::fs::File::create(path)
        .with_context(|| format!("cannot create the telemetry file {}", path.display()))?;
    let path = path.to_path_buf();
    Ok(std::thread::spawn(move || {
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        let context = || format!("cannot write the telemetry file {}", path.display());
        writeln!(w, "{CSV_HEADER}").with_context(context)?;
        for sample in rx {
            csv_row(&sample, &mut w).with_context(context)?;
        }
        w.flush().with_context(context)
    }))
}

fn stage_stats_json(report: &SimulationReport) -> Value {
    let mut m = serde_json::Map::new();
    for (stage, s) in &report.pressure {
        m.insert(
            stage.name().to_string(),
            json!({
                "peak_kpa": s.peak_kpa,
                "min_kpa": s.min_kpa,
                "max_variation_kpa": s.max_variation_kpa,
                "mean_rate_kpa_s": s.mean_rate_kpa_s,
            }),
        );
    }
    Value::Object(m)
}

/// The JSON report.
pub fn report_json(r: &SimulationReport, spec: &SimulationSpec, wall_time_s: f64) -> Value {
    let req = &spec.request;
    let fault = r.fault.map_or(Value::Null, |f| {
        json!({
            "code": f.code,
            "rod": f.rod,
            "injected_at_s": f.injected_at_s,
            "matters_at_s": f.matters_at_s,
            "detected_at_s": f.detected_at_s,
            "stop_commanded_within_ticks": f.stop_commanded_within_ticks,
            "at_rest_at_s": f.at_rest_at_s,
        })
    });
    let surface =
        |s: &Surface| json!({"kind": s.kind().name(), "seat_mm": s.seat_height_m() * 1000.0});
    let moved = |v: Value| if r.refused.is_some() { Value::Null } else { v };
    json!({
        "outcome": r.outcome.name(),
        "refused": r.refused,
        "patient": {"height_mm": req.patient.height_m() * 1000.0, "weight_kg": req.patient.mass_kg()},
        "from": surface(&req.source),
        "to": surface(&req.destination),
        "distance_m": req.distance_m,
        "seed": spec.seed,
        "fault": fault,
        "faults_detected": r.faults_detected.iter().map(|f| json!({"code": f.code.code(), "rod": f.rod, "t_s": f.t_s})).collect::<Vec<_>>(),
        "motion_after_rest_mm": units::mm_from_m(r.motion_after_rest_m),
        "rate_hz": r.rate_hz,
        "ticks": r.ticks,
        "sim_time_s": r.sim_time_s,
        "wall_time_s": wall_time_s,
        "planned_duration_s": r.planned_duration_s,
        "stages": r.stages.iter().map(|s| json!({"name": s.stage.name(), "start_s": s.start_s, "end_s": s.end_s})).collect::<Vec<_>>(),
        // A refused transfer never moved: its rod figures were not computed, so they are null
        // (zeros would read as measured).
        "rods": {
            "max_force_n": moved(json!(r.rods.max_force_n)),
            "min_force_n": moved(json!(r.rods.min_force_n)),
            "max_speed_m_s": moved(json!(r.rods.max_speed_m_s)),
            "max_force_step_n": moved(json!(r.rods.max_force_step_n)),
            "min_length_m": moved(json!(r.rods.min_length_m)),
            "max_length_m": moved(json!(r.rods.max_length_m)),
        },
        "max_joint_deg": moved(json!(r.max_joint_rad.to_degrees())),
        "body_angle_deg": {
            "steady_min": r.body_angle_steady_rad.map(|b| number(b.0.to_degrees())),
            "steady_max": r.body_angle_steady_rad.map(|b| number(b.1.to_degrees())),
        },
        "pressure": stage_stats_json(r),
        "telemetry_dropped": r.telemetry_dropped,
        "patient_variation": {
            "on": spec.person != PersonDraw::as_entered(),
            "true_weight_kg": req.patient.mass_kg() * r.person.weight_factor,
            "weight_factor": r.person.weight_factor,
            "contact_offset_mm": r.person.contact_offset_m * 1000.0,
            "com_offset_mm": r.person.com_offset_m.map(|v| v * 1000.0),
        },
        "measured_load_kg": r.measured_load_kg.map(number),
    })
}

fn readable(r: &SimulationReport, spec: &SimulationSpec, wall_time_s: f64) -> String {
    use std::fmt::Write as _;
    let mut t = String::new();
    let req = &spec.request;
    let _ = writeln!(
        t,
        "Transfer of a {:.0} mm, {:.0} kg patient from a {} ({:.0} mm) to a {} ({:.0} mm), {} m apart, seed {}",
        req.patient.height_m() * 1000.0,
        req.patient.mass_kg(),
        req.source.kind().name(),
        req.source.seat_height_m() * 1000.0,
        req.destination.kind().name(),
        req.destination.seat_height_m() * 1000.0,
        req.distance_m,
        spec.seed
    );
    let p = &r.person;
    if *p == PersonDraw::as_entered() {
        let _ = writeln!(
            t,
            "Patient variation: off (the simulated person is the one entered)"
        );
    } else {
        let _ = writeln!(
            t,
            "Patient variation: true weight {:.1} kg ({:+.1}%), sling contact {:+.1} mm, centre of mass offset ({:+.1}, {:+.1}, {:+.1}) mm",
            req.patient.mass_kg() * p.weight_factor,
            (p.weight_factor - 1.0) * 100.0,
            p.contact_offset_m * 1000.0,
            p.com_offset_m[0] * 1000.0,
            p.com_offset_m[1] * 1000.0,
            p.com_offset_m[2] * 1000.0
        );
    }
    if let Some(kg) = r.measured_load_kg {
        let _ = writeln!(
            t,
            "Load check: the rods measured {kg:.1} kg in the sling (entered {:.1} kg)",
            req.patient.mass_kg()
        );
    }
    let _ = writeln!(t, "Outcome: {}", r.outcome.name());
    if let Some(why) = &r.refused {
        let _ = writeln!(t, "  {why}");
        return t;
    }
    let speedup = if wall_time_s > 0.0 {
        r.sim_time_s / wall_time_s
    } else {
        0.0
    };
    let _ = writeln!(
        t,
        "  {:.1} s simulated at {} Hz ({} ticks) in {:.2} s of wall time ({:.0}× real time)",
        r.sim_time_s, r.rate_hz, r.ticks, wall_time_s, speedup
    );
    if let Some(f) = r.fault {
        let opt = |v: Option<f64>| v.map_or("never".to_string(), |x| format!("{x:.3} s"));
        let _ = writeln!(
            t,
            "Fault {}{}: injected at {}, mattered at {}, detected at {}, stop commanded within {} ticks, at rest at {}",
            f.code,
            f.rod.map_or(String::new(), |r| format!(" (rod {r})")),
            opt(Some(f.injected_at_s)),
            opt(f.matters_at_s),
            opt(f.detected_at_s),
            f.stop_commanded_within_ticks
                .map_or("-".into(), |n| n.to_string()),
            opt(f.at_rest_at_s)
        );
        let _ = writeln!(
            t,
            "  motion after rest: {:.4} mm",
            units::mm_from_m(r.motion_after_rest_m)
        );
    }
    let _ = writeln!(t, "Stages:");
    for s in &r.stages {
        let _ = writeln!(
            t,
            "  {:<17} {:7.2} s .. {:7.2} s ({:5.1} s)",
            s.stage.name(),
            s.start_s,
            s.end_s,
            s.end_s - s.start_s
        );
    }
    let rods = &r.rods;
    let _ = writeln!(t, "Rods (true values):");
    for i in 0..4 {
        let _ = writeln!(
            t,
            "  rod {}: force {:7.1} .. {:7.1} N, length {:.4} .. {:.4} m",
            i + 1,
            rods.min_force_n[i],
            rods.max_force_n[i],
            rods.min_length_m[i],
            rods.max_length_m[i]
        );
    }
    let _ = writeln!(
        t,
        "  fastest rod {:.2} mm/s; largest force change between ticks {:.2} N; largest joint angle {:.1}°",
        rods.max_speed_m_s * 1000.0,
        rods.max_force_step_n,
        r.max_joint_rad.to_degrees()
    );
    if let Some((lo, hi)) = r
        .body_angle_steady_rad
        .map(|(lo, hi)| (lo.to_degrees(), hi.to_degrees()))
    {
        let _ = writeln!(t, "Body angle in steady transport: {lo:.2}° .. {hi:.2}°");
    }
    let _ = writeln!(t, "Back pressure (measured):");
    for (stage, s) in &r.pressure {
        let _ = writeln!(
            t,
            "  {:<9} peak {:5.1} kPa, min {:4.1} kPa, largest variation {:5.1} kPa, mean rate {:4.2} kPa/s",
            stage.name(),
            s.peak_kpa,
            s.min_kpa,
            s.max_variation_kpa,
            s.mean_rate_kpa_s
        );
    }
    if r.telemetry_dropped > 0 {
        let _ = writeln!(t, "Telemetry samples dropped: {}", r.telemetry_dropped);
    }
    t
}
