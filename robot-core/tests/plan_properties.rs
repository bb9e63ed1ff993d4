//! Property tests of the planner: for random patients (height and weight within and around the
//! robot file's range), random surfaces (every kind, seat heights within and around each kind's
//! range) and random distances, the inputs outside a range are refused with a typed error naming
//! the field, and a valid request is either refused with a typed `Infeasible` naming the limit or
//! gives a plan none of whose samples breaks a limit. The plan is sampled four times as densely
//! as the planner checks it, and checked here independently of the planner's own check: rod
//! stroke, joint angles and conditioning, rod speed, acceleration and force (inverse dynamics
//! with the person when carried), the other axes' travel, speed and acceleration, the chassis
//! speed of the stage, and the body-angle band in steady transport. Over the whole run at least
//! [`FEASIBLE_FLOOR`] of the valid requests must plan, so refusing everything does not pass.
//!
//! The default case count keeps the test quick in CI; `PROPTEST_CASES=N` overrides it.

use nalgebra::Vector4;
use proptest::prelude::*;
use robot_core::Pose;
use robot_core::config::{MechanismParams, RobotParams};
use robot_core::mechanism::{MotionState, Payload};
use robot_core::plan::{
    CHASSIS, LIFT, PITCH, Patient, PlanError, Planner, SLEW, SLIDE, Segment, Stage, Surface,
    SurfaceKind, TransferRequest, X, YAW, Z,
};
use robot_core::units::file_mm;

/// Cases per property unless `PROPTEST_CASES` says otherwise: each plans and samples a whole
/// transfer (about 0.1 s in the dev profile), and CI has little time to spare.
const DEFAULT_CASES: u32 = 32;

/// Samples per planner check step (`planner.check_step_ms`): denser than the planner's own check,
/// so that a breach between two of its samples shows.
const SAMPLES_PER_CHECK_STEP: f64 = 4.0;

/// Rounding allowance on a limit, relative to it: the planner checks with an absolute 1e-9 and
/// the limits here are recomputed, not copied, so they may differ in the last bits.
const ROUNDING: f64 = 1e-9;

/// Share of the valid requests drawn that must plan. Measured over 300 cases (2026-12-16): 103
/// valid requests, 100 planned (97%), 3 infeasible. At half that rate, a correct planner fails
/// with 32 cases (about 11 valid requests) with a probability of the order of 1e-6, while one that
/// refuses everything, or a third of what it should plan, fails every time.
const FEASIBLE_FLOOR: f64 = 0.5;

/// How far outside the configured ranges the random inputs go, as a share of the range's width.
const AROUND: f64 = 0.15;

fn config() -> proptest::test_runner::Config {
    // `Config::default()` reads `PROPTEST_CASES`; only its absence gives our default.
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(DEFAULT_CASES);
    proptest::test_runner::Config {
        cases,
        // A failure is kept in the test's output with its shrunk input; no files are written.
        failure_persistence: None,
        ..proptest::test_runner::Config::default()
    }
}

fn planner() -> Planner {
    Planner::new(MechanismParams::shipped(), RobotParams::shipped())
}

/// A value in [min, max] widened by [`AROUND`] on both sides.
fn around(min: f64, max: f64) -> impl Strategy<Value = f64> {
    let pad = (max - min) * AROUND;
    (min - pad)..=(max + pad)
}

fn kind() -> impl Strategy<Value = SurfaceKind> {
    proptest::sample::select(SurfaceKind::ALL.to_vec())
}

/// A surface as asked for: a kind and a seat height in and around the kind's range, or none
/// (the kind's default).
fn surface_input(robot: &RobotParams) -> impl Strategy<Value = (SurfaceKind, Option<f64>)> + use<> {
    let ranges: Vec<(f64, f64)> = SurfaceKind::ALL
        .iter()
        .map(|k| {
            let r = k.seat_range(robot);
            (file_mm(r.min_m), file_mm(r.max_m))
        })
        .collect();
    kind().prop_flat_map(move |k| {
        let i = SurfaceKind::ALL.iter().position(|x| *x == k).unwrap_or(0);
        let (min, max) = ranges[i];
        (Just(k), proptest::option::weighted(0.85, around(min, max)))
    })
}

fn in_range(x: f64, min: f64, max: f64) -> bool {
    x >= min && x <= max
}

fn within(value: f64, limit: f64) -> bool {
    value <= limit + limit.abs() * ROUNDING + ROUNDING
}

/// Checks every dense sample of one segment against every limit; the message names the segment,
/// the time and the limit broken.
fn check_segment(p: &Planner, s: &Segment, patient: &Patient) -> Result<(), String> {
    let r = p.robot();
    let m = p.mechanism();
    let lim = &m.params().limits;
    let step = r.planner.check_step_s / SAMPLES_PER_CHECK_STEP;
    let n = (s.duration_s / step).ceil().max(1.0) as usize;
    let dt = s.duration_s / n as f64;
    let payload = if s.carried {
        patient.payload()
    } else {
        Payload::none()
    };
    let chassis_max = if s.stage == Stage::SteadyTransport {
        r.chassis.transport_speed_max_m_s
    } else {
        r.chassis.near_people_speed_max_m_s
    };
    let axis_limits = [
        (
            "slide",
            SLIDE,
            r.slide.travel_m,
            r.slide.speed_max_m_s,
            r.axes.slide_accel_max_m_s2,
        ),
        (
            "lift",
            LIFT,
            r.lift.travel_m,
            r.lift.speed_max_m_s,
            r.axes.lift_accel_max_m_s2,
        ),
    ];
    let mut last_rod_speeds: Option<[f64; 4]> = None;
    for k in 0..=n {
        let tau = (k as f64 * dt).min(s.duration_s);
        let sp = s.sample(tau);
        let at = format!("{} ({:?}) at {:.4} s", s.label, s.stage, s.t0_s + tau);
        if !sp
            .pos
            .iter()
            .chain(&sp.vel)
            .chain(&sp.acc)
            .all(|v| v.is_finite())
        {
            return Err(format!("{at}: a setpoint is not finite: {sp:?}"));
        }
        let pose = Pose::new(sp.pos[X], sp.pos[Z], sp.pos[PITCH], sp.pos[YAW])
            .map_err(|e| format!("{at}: not a pose: {e}"))?;
        let a = m.analyse(&pose);
        for leg in 0..4 {
            let len = a.legs.rod_lengths_m[leg];
            if !(within(lim.rod_min_m, len) && within(len, lim.rod_max_m)) {
                return Err(format!(
                    "{at}: rod {} is {len} m, outside {}–{} m",
                    leg + 1,
                    lim.rod_min_m,
                    lim.rod_max_m
                ));
            }
            for joint in [a.legs.u_joint_rad[leg], a.legs.s_joint_rad[leg]] {
                if !within(joint.to_degrees().abs(), lim.joint_max_deg) {
                    return Err(format!(
                        "{at}: a joint of leg {} is at {}°, over {}°",
                        leg + 1,
                        joint.to_degrees(),
                        lim.joint_max_deg
                    ));
                }
            }
        }
        if !within(a.condition_number, lim.condition_max) {
            return Err(format!(
                "{at}: condition number {} over {}",
                a.condition_number, lim.condition_max
            ));
        }
        let velocity = Vector4::new(sp.vel[X], sp.vel[Z], sp.vel[PITCH], sp.vel[YAW]);
        let rod_speeds = m.rod_speeds_m_s(&pose, &velocity);
        for (leg, v) in rod_speeds.iter().enumerate() {
            if !within(v.abs(), lim.rod_speed_max_m_s) {
                return Err(format!(
                    "{at}: rod {} moves at {v} m/s, over {} m/s",
                    leg + 1,
                    lim.rod_speed_max_m_s
                ));
            }
            if let Some(prev) = last_rod_speeds {
                let accel = (v - prev[leg]) / dt;
                if !within(accel.abs(), r.rods.accel_max_m_s2) {
                    return Err(format!(
                        "{at}: rod {} accelerates at {accel} m/s², over {} m/s²",
                        leg + 1,
                        r.rods.accel_max_m_s2
                    ));
                }
            }
        }
        last_rod_speeds = Some(rod_speeds);
        let state = MotionState {
            pose,
            velocity,
            acceleration: Vector4::new(sp.acc[X], sp.acc[Z], sp.acc[PITCH], sp.acc[YAW]),
        };
        let forces = m
            .inverse_dynamics(&state, &payload)
            .map_err(|e| format!("{at}: no rod forces: {e}"))?;
        for (leg, f) in forces.iter().enumerate() {
            if !within(f.abs(), lim.rod_force_max_n) {
                return Err(format!(
                    "{at}: rod {} force {f} N over {} N",
                    leg + 1,
                    lim.rod_force_max_n
                ));
            }
        }
        for (name, axis, travel, speed, accel) in axis_limits {
            if !(within(0.0, sp.pos[axis]) && within(sp.pos[axis], travel)) {
                return Err(format!(
                    "{at}: {name} at {} m, outside 0–{travel} m",
                    sp.pos[axis]
                ));
            }
            if !within(sp.vel[axis].abs(), speed) {
                return Err(format!(
                    "{at}: {name} at {} m/s, over {speed}",
                    sp.vel[axis]
                ));
            }
            if !within(sp.acc[axis].abs(), accel) {
                return Err(format!(
                    "{at}: {name} at {} m/s², over {accel}",
                    sp.acc[axis]
                ));
            }
        }
        let slew = [
            (sp.pos[SLEW], r.slewing.range_rad, "range"),
            (sp.vel[SLEW], r.slewing.speed_max_rad_s, "speed"),
            (
                sp.acc[SLEW],
                r.axes.slewing_accel_max_rad_s2,
                "acceleration",
            ),
        ];
        for (value, limit_rad, what) in slew {
            if !within(value.abs(), limit_rad) {
                return Err(format!(
                    "{at}: slewing {what} {value} (rad, /s, /s²) over {limit_rad}"
                ));
            }
        }
        if !within(sp.vel[CHASSIS].abs(), chassis_max) {
            return Err(format!(
                "{at}: chassis at {} m/s, over {chassis_max} m/s",
                sp.vel[CHASSIS]
            ));
        }
        if !within(sp.acc[CHASSIS].abs(), r.axes.chassis_accel_max_m_s2) {
            return Err(format!(
                "{at}: chassis accelerates at {} m/s², over {} m/s²",
                sp.acc[CHASSIS], r.axes.chassis_accel_max_m_s2
            ));
        }
        if s.stage == Stage::SteadyTransport {
            let body = m.body_angle_rad(sp.pos[PITCH]);
            let c = &r.comfort;
            if !(within(c.body_angle_min_rad, body) && within(body, c.body_angle_max_rad)) {
                return Err(format!(
                    "{at}: body angle {body} rad outside the band {}–{} rad",
                    c.body_angle_min_rad, c.body_angle_max_rad
                ));
            }
        }
    }
    Ok(())
}

/// One drawn case: height mm, weight kg, the two surfaces (kind, seat mm) and the distance m.
type Case = (
    f64,
    f64,
    (SurfaceKind, Option<f64>),
    (SurfaceKind, Option<f64>),
    Option<f64>,
);

/// What one drawn case came to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verdict {
    /// An input was outside its range and refused by name.
    Refused,
    /// A valid request the planner found infeasible, naming the limit.
    Infeasible,
    /// A plan, checked sample by sample.
    Planned,
}

/// One drawn case: the patient, both surfaces and the distance, each in and around its range.
fn case() -> impl Strategy<Value = Case> {
    let robot = RobotParams::shipped();
    let p = &robot.patient;
    (
        around(file_mm(p.height_min_m), file_mm(p.height_max_m)),
        around(p.weight_min_kg, p.weight_max_kg),
        surface_input(&robot),
        surface_input(&robot),
        proptest::option::weighted(0.8, around(0.0, robot.planner.default_distance_m * 2.0)),
    )
}

fn check_case(
    p: &Planner,
    (height_mm, weight_kg, from, to, distance_m): Case,
) -> Result<Verdict, TestCaseError> {
    let robot = p.robot();
    let range = &robot.patient;

    let patient = Patient::new(height_mm, weight_kg, robot);
    let valid_patient = in_range(
        height_mm,
        file_mm(range.height_min_m),
        file_mm(range.height_max_m),
    ) && in_range(weight_kg, range.weight_min_kg, range.weight_max_kg);
    match &patient {
        Ok(_) => prop_assert!(valid_patient),
        Err(PlanError::InvalidInput { field, .. }) => {
            prop_assert!(!valid_patient);
            prop_assert!(field == "height_mm" || field == "weight_kg", "{field}");
        }
        Err(e) => prop_assert!(false, "a patient refused with {e:?}"),
    }
    let mut surfaces = Vec::new();
    for (name, (kind, seat_mm)) in [("from", from), ("to", to)] {
        let r = kind.seat_range(robot);
        let valid = seat_mm.is_none_or(|mm| in_range(mm, file_mm(r.min_m), file_mm(r.max_m)));
        match Surface::new(kind, seat_mm, robot, name) {
            Ok(s) => {
                prop_assert!(valid);
                surfaces.push(s);
            }
            Err(PlanError::InvalidInput { field, .. }) => {
                prop_assert!(!valid);
                prop_assert_eq!(field, name);
            }
            Err(e) => prop_assert!(false, "a surface refused with {e:?}"),
        }
    }
    let (Ok(patient), [source, destination]) = (patient, surfaces.as_slice()) else {
        return Ok(Verdict::Refused);
    };
    let request = match TransferRequest::new(patient, *source, *destination, distance_m, robot) {
        Ok(r) => r,
        Err(PlanError::InvalidInput { field, .. }) => {
            let d = distance_m.unwrap_or(robot.planner.default_distance_m);
            prop_assert!(!in_range(d, 0.0, robot.planner.distance_max_m));
            prop_assert_eq!(field, "distance_m");
            return Ok(Verdict::Refused);
        }
        Err(e) => {
            return Err(TestCaseError::fail(format!(
                "a distance refused with {e:?}"
            )));
        }
    };

    match p.plan(&request, &p.parked()) {
        Err(PlanError::Infeasible(why)) => {
            prop_assert!(!why.constraint.is_empty(), "{why:?}");
            Ok(Verdict::Infeasible)
        }
        Err(e) => Err(TestCaseError::fail(format!(
            "a valid request refused with {e:?}"
        ))),
        Ok(plan) => {
            let segments: Vec<&Segment> = plan
                .approach
                .segments()
                .iter()
                .chain(plan.transfer.segments())
                .collect();
            prop_assert_eq!(segments.first().map(|s| s.from), Some(p.parked()));
            // One continuous motion: each segment starts where the one before ended.
            for w in segments.windows(2) {
                prop_assert_eq!(w[0].to, w[1].from, "{} then {}", w[0].label, w[1].label);
            }
            for s in &segments {
                if let Err(broken) = check_segment(p, s, &patient) {
                    prop_assert!(false, "{broken}");
                }
            }
            Ok(Verdict::Planned)
        }
    }
}

#[test]
fn a_random_transfer_is_refused_with_a_typed_error_or_planned_within_every_limit() {
    let p = planner();
    let tally = std::cell::Cell::new((0usize, 0usize, 0usize));
    let mut runner = proptest::test_runner::TestRunner::new(config());
    let result = runner.run(&case(), |inputs| {
        let verdict = check_case(&p, inputs)?;
        let (refused, infeasible, planned) = tally.get();
        tally.set(match verdict {
            Verdict::Refused => (refused + 1, infeasible, planned),
            Verdict::Infeasible => (refused, infeasible + 1, planned),
            Verdict::Planned => (refused, infeasible, planned + 1),
        });
        Ok(())
    });
    if let Err(e) = result {
        panic!("{e}");
    }
    let (refused, infeasible, planned) = tally.get();
    println!("{refused} refused by field, {infeasible} infeasible, {planned} planned");
    let valid = infeasible + planned;
    // A planner that refuses everything would pass every check above; it must not pass this.
    assert!(
        planned > 0 && planned as f64 >= FEASIBLE_FLOOR * valid as f64,
        "only {planned} of {valid} valid requests planned, below the floor of {FEASIBLE_FLOOR}"
    );
}
