//! Whole transfers on the simulated robot: the paper's ten subjects, every fault kind in every
//! motion stage, the emergency stop, determinism and refusal.

use robot_core::config::{MechanismParams, RobotParams};
use robot_core::hardware::sim::{FaultKind, InjectedFault};
use robot_core::hardware::world::PersonDraw;
use robot_core::plan::{PAPER_SUBJECTS, Patient, Stage, Surface, SurfaceKind, TransferRequest};
use robot_core::simulation::{Outcome, Simulation, SimulationReport, SimulationSpec, code_for};
use robot_core::tactile::SurveyStage;
use robot_core::units::file_deg;

const RATE_HZ: f64 = 1000.0;

fn request(
    robot: &RobotParams,
    height_mm: f64,
    weight_kg: f64,
    from: SurfaceKind,
    to: SurfaceKind,
) -> TransferRequest {
    TransferRequest::new(
        Patient::new(height_mm, weight_kg, robot).unwrap(),
        Surface::new(from, None, robot, "from").unwrap(),
        Surface::new(to, None, robot, "to").unwrap(),
        None,
        robot,
    )
    .unwrap()
}

fn run_with(
    robot: &RobotParams,
    request: TransferRequest,
    faults: Vec<InjectedFault>,
    seed: u64,
) -> SimulationReport {
    let spec = SimulationSpec {
        request,
        seed,
        faults,
        rate_hz: RATE_HZ,
        person: PersonDraw::for_seed(seed),
    };
    match Simulation::new(&MechanismParams::shipped(), robot, spec) {
        Ok(sim) => sim.run(),
        Err(report) => *report,
    }
}

fn run(request: TransferRequest, faults: Vec<InjectedFault>, seed: u64) -> SimulationReport {
    run_with(&RobotParams::shipped(), request, faults, seed)
}

const PAIRS: [(SurfaceKind, SurfaceKind); 5] = [
    (SurfaceKind::Chair, SurfaceKind::Bed),
    (SurfaceKind::Wheelchair, SurfaceKind::Sofa),
    (SurfaceKind::Bed, SurfaceKind::Commode),
    (SurfaceKind::Sofa, SurfaceKind::Wheelchair),
    (SurfaceKind::Commode, SurfaceKind::Chair),
];

#[test]
fn the_papers_ten_subjects_complete_within_every_limit() {
    let robot = RobotParams::shipped();
    let mech = MechanismParams::shipped();
    let l = &mech.limits;
    let mut overall = [(0.0f64, f64::INFINITY, 0.0f64, 0.0f64); 4];
    for (i, (h, w)) in PAPER_SUBJECTS.into_iter().enumerate() {
        let (from, to) = PAIRS[i % PAIRS.len()];
        let r = run(request(&robot, h, w, from, to), vec![], i as u64);
        let who = format!("subject {} ({h} mm, {w} kg, {from:?} to {to:?})", i + 1);
        assert_eq!(r.outcome, Outcome::Completed, "{who}: {r:?}");
        // The simulated person is not the one entered, and the robot weighed the real one.
        assert_ne!(r.person, PersonDraw::as_entered(), "{who}");
        let true_kg = w * r.person.weight_factor;
        let measured = r.measured_load_kg.expect("the robot weighed the person");
        eprintln!(
            "{who}: true {true_kg:.1} kg, measured {measured:.1} kg, contact {:+.1} mm",
            r.person.contact_offset_m * 1000.0
        );
        assert!(
            (measured - true_kg).abs() < 0.03 * true_kg,
            "{who}: measured {measured} kg, true {true_kg} kg"
        );
        assert!(
            r.faults_detected.is_empty(),
            "{who}: {:?}",
            r.faults_detected
        );
        let stages: Vec<Stage> = r.stages.iter().map(|s| s.stage).collect();
        assert_eq!(stages, Stage::ALL.to_vec(), "{who}");
        for k in 0..4 {
            assert!(
                r.rods.min_length_m[k] >= l.rod_min_m && r.rods.max_length_m[k] <= l.rod_max_m,
                "{who}: rod {k}"
            );
            assert!(
                r.rods.max_force_n[k].abs() <= l.rod_force_max_n
                    && r.rods.min_force_n[k].abs() <= l.rod_force_max_n,
                "{who}"
            );
        }
        assert!(
            r.rods.max_speed_m_s <= l.rod_speed_max_m_s + 1e-9,
            "{who}: {}",
            r.rods.max_speed_m_s
        );
        // Smooth: no force jumps between ticks.
        assert!(
            r.rods.max_force_step_n < 10.0,
            "{who}: {}",
            r.rods.max_force_step_n
        );
        assert!(
            r.max_joint_rad.to_degrees() <= l.joint_max_deg,
            "{who}: {} rad",
            r.max_joint_rad
        );
        let (lo, hi) = r
            .body_angle_steady_rad
            .map(|(lo, hi)| (lo.to_degrees(), hi.to_degrees()))
            .expect("steady transport happened");
        let band_deg = (
            file_deg(robot.comfort.body_angle_min_rad),
            file_deg(robot.comfort.body_angle_max_rad),
        );
        assert!(lo >= band_deg.0 && hi <= band_deg.1, "{who}: {lo}..{hi}");
        assert_eq!(r.pressure.len(), 4, "{who}");
        for (k, (stage, s)) in r.pressure.iter().enumerate() {
            assert_eq!(*stage, SurveyStage::ALL[k]);
            assert!(
                s.peak_kpa > s.min_kpa && s.min_kpa > 0.0,
                "{who}: {stage:?} {s:?}"
            );
            let o = &mut overall[k];
            *o = (
                o.0.max(s.peak_kpa),
                o.1.min(s.min_kpa),
                o.2.max(s.max_variation_kpa),
                o.3 + s.mean_rate_kpa_s / 10.0,
            );
        }
    }
    // The figures docs/COMFORT.md reports (the paper's: 26.6, 4.5, 24.1 kPa and 5.2 kPa/s).
    for (k, stage) in SurveyStage::ALL.iter().enumerate() {
        let (peak, min, var, rate) = overall[k];
        eprintln!(
            "{:<9} peak {peak:5.1} kPa  min {min:4.1} kPa  largest variation {var:5.1} kPa  mean rate {rate:4.2} kPa/s",
            stage.name()
        );
    }
    let peak = overall.iter().map(|o| o.0).fold(0.0, f64::max);
    let min = overall.iter().map(|o| o.1).fold(f64::INFINITY, f64::min);
    // Of the paper's order: within a factor of two of its figures.
    assert!((13.3..=53.2).contains(&peak), "{peak}");
    assert!((2.25..=9.0).contains(&min), "{min}");
}

/// Runs one fault injected `fraction` of the way into a stage of the baseline transfer.
fn fault_case(
    kind: FaultKind,
    stage: Stage,
    baseline: &SimulationReport,
    req: TransferRequest,
) -> (InjectedFault, SimulationReport) {
    let timing = baseline.stages.iter().find(|s| s.stage == stage).unwrap();
    let at_s = timing.start_s + 0.4 * (timing.end_s - timing.start_s);
    let fault = InjectedFault {
        kind,
        rod: kind.needs_rod().then_some(1),
        at_s,
    };
    (fault, run(req, vec![fault], 11))
}

#[test]
fn every_fault_in_every_motion_stage_is_detected_stopped_and_recorded() {
    let robot = RobotParams::shipped();
    let req = request(&robot, 1750.0, 78.0, SurfaceKind::Chair, SurfaceKind::Bed);
    let baseline = run(req, vec![], 11);
    assert_eq!(baseline.outcome, Outcome::Completed);
    let mut caught = 0;
    for stage in Stage::ALL {
        for kind in FaultKind::ALL {
            let (fault, r) = fault_case(kind, stage, &baseline, req);
            let what = format!("{} in {}", kind.spec_name(), stage.name());
            let f = r.fault.expect("a fault report");
            match f.matters_at_s {
                None => {
                    // It never mattered (an obstacle while the chassis no longer moves; a stall of a
                    // rod not commanded again): the transfer goes on.
                    assert_eq!(r.outcome, Outcome::Completed, "{what}: {r:?}");
                    assert!(r.faults_detected.is_empty(), "{what}");
                }
                Some(matters) => {
                    caught += 1;
                    assert_eq!(r.outcome, Outcome::Held, "{what}: {f:?}");
                    let detected = f
                        .detected_at_s
                        .unwrap_or_else(|| panic!("{what}: not detected: {f:?}"));
                    assert!(matters >= fault.at_s - 1e-9, "{what}");
                    assert!(
                        detected - matters <= 0.250 + 1e-9,
                        "{what}: detected {:.3} s after it mattered",
                        detected - matters
                    );
                    assert!(f.stop_commanded_within_ticks.unwrap() <= 2, "{what}: {f:?}");
                    let rest = f
                        .at_rest_at_s
                        .unwrap_or_else(|| panic!("{what}: never at rest"));
                    assert!(
                        rest - detected <= 1.0,
                        "{what}: at rest {:.3} s after detection",
                        rest - detected
                    );
                    assert!(
                        r.motion_after_rest_m < 0.01e-3,
                        "{what}: {} m after rest",
                        r.motion_after_rest_m
                    );
                    let code = code_for(kind).code();
                    assert_eq!(f.code, code, "{what}");
                    assert_eq!(r.faults_detected[0].code.code(), code, "{what}");
                    if kind.needs_rod() {
                        assert_eq!(f.rod, Some(1), "{what}");
                    }
                }
            }
        }
    }
    // Most of the matrix must be real detections, not transfers that sailed past.
    assert!(caught >= 24, "{caught}");
}

#[test]
fn an_emergency_stop_acts_on_the_next_tick() {
    let robot = RobotParams::shipped();
    let req = request(
        &robot,
        1650.0,
        55.0,
        SurfaceKind::Wheelchair,
        SurfaceKind::Bed,
    );
    let r = run(
        req,
        vec![InjectedFault {
            kind: FaultKind::EmergencyStop,
            rod: None,
            at_s: 50.0004,
        }],
        2,
    );
    let f = r.fault.unwrap();
    assert!((f.detected_at_s.unwrap() - 50.001).abs() < 1e-9, "{f:?}");
    assert_eq!(f.stop_commanded_within_ticks, Some(0));
    assert_eq!(r.outcome, Outcome::Held);
}

#[test]
fn the_same_seed_gives_the_same_report() {
    let robot = RobotParams::shipped();
    let req = request(
        &robot,
        1800.0,
        85.0,
        SurfaceKind::Sofa,
        SurfaceKind::Commode,
    );
    let faults = vec![InjectedFault {
        kind: FaultKind::RodStall,
        rod: Some(3),
        at_s: 60.0,
    }];
    let a = run(req, faults.clone(), 42);
    let b = run(req, faults.clone(), 42);
    assert_eq!(a, b);
    let c = run(req, faults, 43);
    assert_ne!(a.pressure, c.pressure, "noise must depend on the seed");
}

#[test]
fn an_infeasible_transfer_is_refused_before_anything_moves() {
    let mut robot = RobotParams::shipped();
    robot.lift.travel_m = 0.05;
    robot.planner.rise_m = 0.0;
    robot.planner.seat_clearance_m = 0.04;
    robot.planner.load_engage_m = 0.03;
    let req = request(&robot, 1880.0, 90.0, SurfaceKind::Chair, SurfaceKind::Bed);
    let r = run_with(&robot, req, vec![], 1);
    assert_eq!(r.outcome, Outcome::Refused);
    let why = r.refused.unwrap();
    assert!(
        why.contains("infeasible plan") && why.contains("t = "),
        "{why}"
    );
    assert_eq!(r.ticks, 0);
}

/// A transfer of the first paper subject whose real weight is `factor` times the entered one.
fn wrong_weight(factor: f64) -> SimulationReport {
    let robot = RobotParams::shipped();
    let (h, w) = PAPER_SUBJECTS[0];
    let spec = SimulationSpec {
        request: request(&robot, h, w, SurfaceKind::Chair, SurfaceKind::Bed),
        seed: 3,
        faults: vec![],
        rate_hz: RATE_HZ,
        person: PersonDraw::for_seed(3).with_weight_factor(factor),
    };
    match Simulation::new(&MechanismParams::shipped(), &robot, spec) {
        Ok(sim) => sim.run(),
        Err(report) => *report,
    }
}

#[test]
fn a_weight_entered_wrong_beyond_the_margin_holds_just_off_the_seat() {
    let margin = RobotParams::shipped().load_check.margin_fraction;
    for factor in [1.0 + margin + 0.1, 1.0 - margin - 0.1] {
        let r = wrong_weight(factor);
        assert_eq!(r.outcome, Outcome::Held, "factor {factor}: {r:?}");
        let codes: Vec<&str> = r.faults_detected.iter().map(|f| f.code.code()).collect();
        assert_eq!(codes, vec!["load_mismatch"], "factor {factor}");
        // Held in the lift, before steady transport: the person is just off the seat.
        assert!(
            r.stages.iter().all(|s| s.stage != Stage::SteadyTransport),
            "factor {factor}: {:?}",
            r.stages
        );
        let measured = r.measured_load_kg.unwrap();
        let (_, w) = PAPER_SUBJECTS[0];
        assert!(
            (measured - w * factor).abs() < 0.05 * w * factor,
            "{measured}"
        );
        assert!(
            r.motion_after_rest_m < 0.05e-3,
            "{} m",
            r.motion_after_rest_m
        );
    }
}

#[test]
fn a_weight_entered_wrong_within_the_margin_completes() {
    let margin = RobotParams::shipped().load_check.margin_fraction;
    for factor in [1.0 + margin - 0.05, 1.0 - margin + 0.05] {
        let r = wrong_weight(factor);
        assert_eq!(r.outcome, Outcome::Completed, "factor {factor}: {r:?}");
        assert!(r.faults_detected.is_empty(), "{:?}", r.faults_detected);
    }
}
