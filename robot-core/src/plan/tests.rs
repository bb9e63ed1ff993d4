//! Tests of the planner.

use super::*;
use crate::config::{MechanismParams, RobotParams};

fn planner() -> Planner {
    Planner::new(MechanismParams::shipped(), RobotParams::shipped())
}

fn request(
    p: &Planner,
    height_mm: f64,
    weight_kg: f64,
    from: (SurfaceKind, Option<f64>),
    to: (SurfaceKind, Option<f64>),
) -> TransferRequest {
    let robot = p.robot();
    TransferRequest::new(
        Patient::new(height_mm, weight_kg, robot).unwrap(),
        Surface::new(from.0, from.1, robot, "from").unwrap(),
        Surface::new(to.0, to.1, robot, "to").unwrap(),
        None,
        robot,
    )
    .unwrap()
}

#[test]
fn the_papers_ten_subjects_plan_on_several_surface_pairs() {
    let p = planner();
    let pairs = [
        (SurfaceKind::Chair, SurfaceKind::Bed),
        (SurfaceKind::Wheelchair, SurfaceKind::Sofa),
        (SurfaceKind::Bed, SurfaceKind::Commode),
        (SurfaceKind::Sofa, SurfaceKind::Wheelchair),
    ];
    for (h, w) in PAPER_SUBJECTS {
        for (from, to) in pairs {
            let req = request(&p, h, w, (from, None), (to, None));
            let plan = p
                .plan(&req, &p.parked())
                .unwrap_or_else(|e| panic!("{h} mm {w} kg {from:?}->{to:?}: {e}"));
            let stages: Vec<Stage> = plan.transfer.segments().iter().map(|s| s.stage).collect();
            assert_eq!(stages.first(), Some(&Stage::Lift));
            assert!(stages.contains(&Stage::SteadyTransport));
            assert_eq!(stages.last(), Some(&Stage::Lower));
            // The person ends at the destination's contact height: load fully on the seat.
            let end = plan.transfer.end().unwrap();
            let contact = p.contact_height_m(&req.destination, &req.patient);
            assert!((p.platform_height_m(&end) - contact).abs() < 1e-9);
            assert!((p.sling_position_m(&end) - plan.destination_position_m).abs() < 1e-9);
        }
    }
}

#[test]
fn steady_transport_holds_the_body_angle_in_the_band() {
    let p = planner();
    let plan = p
        .plan(
            &request(
                &p,
                1750.0,
                78.0,
                (SurfaceKind::Chair, None),
                (SurfaceKind::Bed, None),
            ),
            &p.parked(),
        )
        .unwrap();
    let c = &p.robot().comfort;
    for s in plan
        .transfer
        .segments()
        .iter()
        .filter(|s| s.stage == Stage::SteadyTransport)
    {
        for k in 0..=20 {
            let sp = s.sample(s.duration_s * k as f64 / 20.0);
            let body_rad = p.mechanism().body_angle_rad(sp.pos[PITCH]);
            assert!(
                body_rad >= c.body_angle_min_rad && body_rad <= c.body_angle_max_rad,
                "{body_rad} rad"
            );
        }
    }
}

#[test]
fn segments_join_at_rest_so_velocity_and_acceleration_are_continuous() {
    let p = planner();
    let plan = p
        .plan(
            &request(
                &p,
                1650.0,
                55.0,
                (SurfaceKind::Wheelchair, None),
                (SurfaceKind::Bed, None),
            ),
            &p.parked(),
        )
        .unwrap();
    for s in plan
        .approach
        .segments()
        .iter()
        .chain(plan.transfer.segments())
    {
        for end in [s.sample(0.0), s.sample(s.duration_s)] {
            assert!(
                end.vel.iter().chain(&end.acc).all(|v| v.abs() < 1e-12),
                "{}",
                s.label
            );
        }
    }
    // Back to back in time.
    let segs = plan.transfer.segments();
    for w in segs.windows(2) {
        assert!((w[0].t0_s + w[0].duration_s - w[1].t0_s).abs() < 1e-9);
        assert_eq!(w[0].to, w[1].from);
    }
}

#[test]
fn patients_and_seats_outside_the_range_are_refused_by_name() {
    let robot = RobotParams::shipped();
    let err = Patient::new(1400.0, 70.0, &robot).unwrap_err();
    assert!(
        err.to_string().contains("height_mm") && err.to_string().contains("1500–1880 mm"),
        "{err}"
    );
    let err = Patient::new(1700.0, 95.0, &robot).unwrap_err();
    assert!(
        err.to_string().contains("weight_kg") && err.to_string().contains("50–90 kg"),
        "{err}"
    );
    let err = Surface::new(SurfaceKind::Bed, Some(900.0), &robot, "to").unwrap_err();
    assert!(
        err.to_string().contains("to = 900") && err.to_string().contains("bed"),
        "{err}"
    );
    let patient = Patient::new(1700.0, 70.0, &robot).unwrap();
    let chair = Surface::new(SurfaceKind::Chair, None, &robot, "from").unwrap();
    let err = TransferRequest::new(patient, chair, chair, Some(-1.0), &robot).unwrap_err();
    assert!(err.to_string().contains("distance_m"), "{err}");
}

#[test]
fn an_infeasible_plan_names_the_constraint_the_time_and_the_value() {
    // A lift too short for a high bed: the planner must refuse, not clamp.
    let mut robot = RobotParams::shipped();
    robot.lift.travel_m = 0.1;
    robot.planner.rise_m = 0.0;
    let p = Planner::new(MechanismParams::shipped(), robot);
    let req = request(
        &p,
        1880.0,
        90.0,
        (SurfaceKind::Chair, Some(380.0)),
        (SurfaceKind::Bed, Some(750.0)),
    );
    match p.plan(&req, &p.parked()) {
        Err(PlanError::Infeasible(inf)) => {
            assert!(!inf.constraint.is_empty());
            assert!(inf.time_s >= 0.0);
            let text = inf.to_string();
            assert!(
                text.contains(&inf.constraint) && text.contains("t = "),
                "{text}"
            );
        }
        other => panic!("expected an infeasible plan, got {other:?}"),
    }
}

#[test]
fn the_comfort_governor_stretches_the_lift_and_keeps_the_predicted_rate_under_its_limit() {
    let on = planner();
    let mut robot = RobotParams::shipped();
    robot.comfort.governor = false;
    let off = Planner::new(MechanismParams::shipped(), robot);
    let req = request(
        &on,
        1800.0,
        85.0,
        (SurfaceKind::Chair, None),
        (SurfaceKind::Bed, None),
    );
    let governed = on.plan(&req, &on.parked()).unwrap();
    let free = off.plan(&req, &off.parked()).unwrap();
    let first = |p: &Plan| p.transfer.segments()[0];
    assert!(first(&governed).governor_stretch > 1.0);
    assert!(first(&governed).duration_s > first(&free).duration_s);
    let model = TactileModel::new(
        &on.robot().tactile,
        on.robot().planner.transport_body_angle_rad,
    );
    let limit = on.robot().comfort.pressure_rate_max_kpa_s;
    for s in governed.transfer.segments() {
        let rate = check::predicted_pressure_rate(&on, &model, s, &req.patient);
        assert!(rate <= limit * 1.000001, "{}: {rate}", s.label);
    }
    let rate_free = check::predicted_pressure_rate(&off, &model, &first(&free), &req.patient);
    assert!(rate_free > limit, "{rate_free}");
}

#[test]
fn a_lowering_from_a_stopped_pose_ends_on_the_surface() {
    let p = planner();
    let req = request(
        &p,
        1700.0,
        72.0,
        (SurfaceKind::Chair, None),
        (SurfaceKind::Bed, None),
    );
    let plan = p.plan(&req, &p.parked()).unwrap();
    let mid_transport = plan
        .transfer
        .segments()
        .iter()
        .find(|s| s.stage == Stage::SteadyTransport)
        .unwrap();
    let stopped = mid_transport.sample(mid_transport.duration_s / 2.0).pos;
    let sofa = Surface::new(SurfaceKind::Sofa, None, p.robot(), "surface").unwrap();
    let m = p
        .lowering(
            &stopped,
            &sofa,
            &req.patient,
            Stage::Lower,
            p.robot().planner.recovery_speed_fraction,
        )
        .unwrap();
    let end = m.end().unwrap();
    assert!((p.platform_height_m(&end) - p.contact_height_m(&sofa, &req.patient)).abs() < 1e-9);
    // Slower than the same move at the normal fraction.
    let fast = p
        .lowering(
            &stopped,
            &sofa,
            &req.patient,
            Stage::Lower,
            p.robot().planner.speed_fraction,
        )
        .unwrap();
    assert!(m.duration_s() > fast.duration_s());
}

#[test]
fn a_start_with_encoder_noise_just_outside_the_travel_still_plans() {
    let p = planner();
    let mut start = p.parked();
    start[LIFT] = -6e-6;
    start[SLIDE] += 3e-6;
    let req = request(
        &p,
        1700.0,
        72.0,
        (SurfaceKind::Chair, None),
        (SurfaceKind::Bed, None),
    );
    p.plan(&req, &start)
        .expect("a few micrometres of noise must not refuse a transfer");
}
