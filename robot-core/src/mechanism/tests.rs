//! Tests of the mechanism model. Where a test needs positions it recomputes them here from the
//! design note's definitions, so that it checks the model rather than repeating it.

use super::*;
use crate::config::MechanismParams;
use nalgebra::Matrix3;

fn shipped() -> Mechanism {
    Mechanism::new(MechanismParams::shipped())
}

fn with(edit: impl FnOnce(&mut MechanismParams)) -> Mechanism {
    let mut params = MechanismParams::shipped();
    edit(&mut params);
    Mechanism::new(params)
}

fn pose(x: f64, z: f64, pitch_deg: f64, yaw_deg: f64) -> Pose {
    Pose::from_degrees(x, z, pitch_deg, yaw_deg).unwrap()
}

/// A few poses spread over the usable workspace, some with yaw.
fn sample_poses() -> Vec<Pose> {
    vec![
        pose(0.0, 0.46, 0.0, 0.0),
        pose(0.08, 0.50, 5.0, 0.0),
        pose(-0.12, 0.42, -5.0, 0.0),
        pose(0.05, 0.47, 8.0, 6.0),
        pose(-0.03, 0.44, -3.0, -9.0),
        pose(0.15, 0.40, 10.0, 2.0),
    ]
}

// --- An independent statement of the design note's geometry --------------------------------

fn rotation(p: &Pose) -> Matrix3<f64> {
    let (sb, cb) = p.pitch_rad().sin_cos();
    let (sg, cg) = p.yaw_rad().sin_cos();
    let rz = Matrix3::new(cg, -sg, 0.0, sg, cg, 0.0, 0.0, 0.0, 1.0);
    let ry = Matrix3::new(cb, 0.0, sb, 0.0, 1.0, 0.0, -sb, 0.0, cb);
    rz * ry
}

fn centre(m: &Mechanism, p: &Pose) -> Vector3<f64> {
    let l = m.params().geometry.base_radius_m;
    Vector3::new(p.x_m(), (p.x_m() - l) * p.yaw_rad().tan(), p.z_m())
}

fn base_anchor(m: &Mechanism, i: usize) -> Vector3<f64> {
    let l = m.params().geometry.base_radius_m;
    let a = (i as f64) * std::f64::consts::FRAC_PI_2;
    Vector3::new(l * a.cos(), l * a.sin(), 0.0)
}

fn platform_anchor(m: &Mechanism, p: &Pose, i: usize) -> Vector3<f64> {
    let g = &m.params().geometry;
    let psi = g.skew_rad;
    let quarter = std::f64::consts::FRAC_PI_2;
    let theta = [0.0, quarter + psi, 2.0 * quarter, 3.0 * quarter - psi][i];
    let b = Vector3::new(theta.cos(), theta.sin(), 0.0) * g.platform_radius_m;
    centre(m, p) + rotation(p) * b
}

fn rods(m: &Mechanism, p: &Pose) -> [f64; 4] {
    std::array::from_fn(|i| (platform_anchor(m, p, i) - base_anchor(m, i)).norm())
}

// --- Inverse kinematics -----------------------------------------------------------------------

#[test]
fn inverse_kinematics_matches_the_design_note_definitions() {
    let m = shipped();
    for p in sample_poses() {
        let got = m.inverse_kinematics(&p).rod_lengths_m;
        let want = rods(&m, &p);
        for i in 0..4 {
            assert!(
                (got[i] - want[i]).abs() < 1e-12,
                "{p:?} leg {i}: {got:?} vs {want:?}"
            );
        }
    }
}

#[test]
fn the_home_pose_has_neutral_joints_and_mirror_symmetric_legs() {
    let m = shipped();
    let legs = m.inverse_kinematics(&m.home());
    for i in 0..4 {
        // Exactly: the neutrals are the home pose's rod directions, and the CLI and the APIs
        // report these zeros.
        assert_eq!(legs.u_joint_rad[i], 0.0);
        assert_eq!(legs.s_joint_rad[i], 0.0);
    }
    // Legs 2 and 4 mirror each other about the X–Z plane.
    assert!((legs.rod_lengths_m[1] - legs.rod_lengths_m[3]).abs() < 1e-12);
}

#[test]
fn a_sagittal_pose_keeps_legs_two_and_four_mirrored() {
    let m = shipped();
    let legs = m.inverse_kinematics(&pose(0.1, 0.5, 7.0, 0.0));
    assert!((legs.rod_lengths_m[1] - legs.rod_lengths_m[3]).abs() < 1e-12);
    assert!((legs.u_joint_rad[1] - legs.u_joint_rad[3]).abs() < 1e-12);
}

#[test]
fn leg_one_stays_perpendicular_to_the_platform_y_axis() {
    // The UPR constraint that gives y = (x − L)·tan γ.
    let m = shipped();
    for p in sample_poses() {
        let leg1 = platform_anchor(&m, &p, 0) - base_anchor(&m, 0);
        let y_axis = rotation(&p) * Vector3::y();
        assert!(leg1.dot(&y_axis).abs() < 1e-12, "{p:?}");
        assert!((m.y_m(&p) - centre(&m, &p).y).abs() < 1e-15);
    }
}

#[test]
fn joint_angles_measure_the_turn_from_neutral() {
    let m = shipped();
    let p = pose(0.1, 0.5, 6.0, 3.0);
    let legs = m.inverse_kinematics(&p);
    let home = m.home();
    for i in 0..4 {
        let now = (platform_anchor(&m, &p, i) - base_anchor(&m, i)).normalize();
        let neutral = (platform_anchor(&m, &home, i) - base_anchor(&m, i)).normalize();
        let u = now.dot(&neutral).clamp(-1.0, 1.0).acos();
        let s = now.dot(&(rotation(&p) * neutral)).clamp(-1.0, 1.0).acos();
        assert!((legs.u_joint_rad[i] - u).abs() < 1e-7, "leg {i}");
        assert!((legs.s_joint_rad[i] - s).abs() < 1e-7, "leg {i}");
    }
}

#[test]
fn the_analytic_jacobian_matches_central_differences() {
    let m = shipped();
    let h = 1e-6;
    for p in sample_poses() {
        let j = m.jacobian(&p);
        for col in 0..4 {
            let mut plus = p.q();
            let mut minus = p.q();
            plus[col] += h;
            minus[col] -= h;
            let rp = rods(&m, &Pose::from_q(&plus).unwrap());
            let rm = rods(&m, &Pose::from_q(&minus).unwrap());
            for row in 0..4 {
                let fd = (rp[row] - rm[row]) / (2.0 * h);
                assert!(
                    (j[(row, col)] - fd).abs() < 1e-7,
                    "{p:?} J[{row},{col}] {} vs {fd}",
                    j[(row, col)]
                );
            }
        }
    }
}

#[test]
fn the_condition_number_is_the_ratio_of_extreme_singular_values() {
    let m = shipped();
    let j = m.jacobian(&pose(0.05, 0.48, 4.0, 0.0));
    let eig = (j.transpose() * j).symmetric_eigenvalues();
    let want = (eig.max() / eig.min()).sqrt();
    assert!((condition_number(&j) - want).abs() / want < 1e-8);
}

// --- Limits ------------------------------------------------------------------------------------

#[test]
fn the_home_pose_is_within_every_limit() {
    let m = shipped();
    let a = m.analyse(&m.home());
    assert!(a.within_limits(), "{:?}", a.violations);
    assert!(m.is_reachable(&m.home()));
}

#[test]
fn every_violated_limit_is_listed() {
    let m = shipped();
    // Far up and tilted: long rods, bent joints.
    let a = m.analyse(&pose(0.0, 0.75, 30.0, 0.0));
    let constraints: Vec<&str> = a.violations.iter().map(|v| v.constraint()).collect();
    assert!(constraints.contains(&"rod_max_m"), "{constraints:?}");
    assert!(constraints.contains(&"joint_max_deg"), "{constraints:?}");
    assert!(!m.is_reachable(&pose(0.0, 0.75, 30.0, 0.0)));
    // Low: short rods.
    let a = m.analyse(&pose(0.0, 0.25, 0.0, 0.0));
    assert!(
        a.violations
            .iter()
            .any(|v| matches!(v, Violation::RodTooShort { .. }))
    );
    // Every rod-length violation names its leg and the limit.
    for v in &a.violations {
        if let Violation::RodTooShort { leg, min_m, .. } = v {
            assert!((1..=4).contains(leg));
            assert_eq!(*min_m, 0.32);
            assert!(v.to_string().contains("rod_min_m"));
        }
    }
}

#[test]
fn a_tight_condition_bound_is_reported_as_a_violation() {
    let m = with(|p| p.limits.condition_max = 1.0);
    let a = m.analyse(&m.home());
    assert_eq!(a.violations.len(), 1);
    assert_eq!(a.violations[0].constraint(), "condition_max");
    assert!(!m.is_reachable(&m.home()));
}

#[test]
fn out_of_range_angles_are_refused_by_name() {
    let err = Pose::from_degrees(0.0, 0.4, 0.0, 95.0).unwrap_err();
    assert!(err.to_string().contains("yaw_deg"), "{err}");
    let err = Pose::from_degrees(f64::NAN, 0.4, 0.0, 0.0).unwrap_err();
    assert!(err.to_string().contains("x_m"), "{err}");
}

// --- The paper's singular layout ----------------------------------------------------------------

#[test]
fn the_papers_radial_layout_is_singular_at_home_and_says_so() {
    let m = with(|p| p.geometry.skew_rad = 0.0);
    let a = m.analyse(&m.home());
    assert!(
        a.condition_number > SINGULAR_CONDITION,
        "{}",
        a.condition_number
    );
    assert!(
        a.violations
            .iter()
            .any(|v| v.constraint() == "condition_max")
    );
    let payload = Payload::new(90.0, 1.8).unwrap();
    match m.static_forces(&m.home(), &payload) {
        Err(MechanismError::Singular { .. }) => {}
        other => panic!("expected a singularity, got {other:?}"),
    }
}

#[test]
fn the_skewed_layout_is_well_conditioned_at_home() {
    let m = shipped();
    let a = m.analyse(&m.home());
    assert!(a.condition_number < 20.0, "{}", a.condition_number);
}

// --- Forward kinematics -------------------------------------------------------------------------

#[test]
fn forward_kinematics_recovers_the_pose_from_home() {
    let m = shipped();
    for p in sample_poses() {
        let rods = m.inverse_kinematics(&p).rod_lengths_m;
        let fk = m.forward_kinematics(&rods, &m.home()).unwrap();
        assert!(fk.residual_m < 1e-9);
        assert!(
            (fk.pose.q() - p.q()).amax() < 1e-7,
            "{p:?} -> {:?}",
            fk.pose
        );
        assert!((fk.y_m - m.y_m(&p)).abs() < 1e-7);
        // The answer's own rods are the ones asked for.
        let back = m.inverse_kinematics(&fk.pose).rod_lengths_m;
        for i in 0..4 {
            assert!((back[i] - rods[i]).abs() < 1e-9);
        }
    }
}

#[test]
fn forward_kinematics_from_a_near_guess_takes_few_iterations() {
    let m = shipped();
    let p = pose(0.1, 0.5, 5.0, 0.0);
    let rods = m.inverse_kinematics(&p).rod_lengths_m;
    let guess = pose(0.099, 0.501, 5.1, 0.0);
    let fk = m.forward_kinematics(&rods, &guess).unwrap();
    assert!(fk.iterations <= 5, "{}", fk.iterations);
}

#[test]
fn forward_kinematics_refuses_lengths_outside_the_stroke() {
    let m = shipped();
    let err = m
        .forward_kinematics(&[0.45, 0.45, 0.7, 0.45], &m.home())
        .unwrap_err();
    match &err {
        MechanismError::InvalidInput { field, .. } => assert_eq!(field, "rod_lengths_m[2]"),
        other => panic!("{other:?}"),
    }
    assert!(err.to_string().contains("0.32..0.6"), "{err}");
}

#[test]
fn forward_kinematics_fails_loudly_rather_than_returning_a_wrong_pose() {
    let m = shipped();
    // Inside the stroke one by one, but no pose of this mechanism has all four.
    let result = m.forward_kinematics(&[0.32, 0.6, 0.6, 0.32], &m.home());
    match result {
        Err(MechanismError::NotConverged { .. }) => {}
        Ok(fk) => {
            // If it claims an answer, the answer must be exact.
            let back = m.inverse_kinematics(&fk.pose).rod_lengths_m;
            let err: f64 = back
                .iter()
                .zip([0.32, 0.6, 0.6, 0.32])
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(err < 1e-9, "claimed {fk:?} with residual {err}");
        }
        Err(other) => panic!("{other:?}"),
    }
}

// --- Statics and dynamics -----------------------------------------------------------------------

fn potential_energy(m: &Mechanism, p: &Pose, payload_kg: f64) -> f64 {
    let mass = &m.params().mass;
    let c = centre(m, p);
    let payload_com = c + rotation(p) * Vector3::from(mass.payload_com_m);
    let mut energy = GRAVITY_M_S2 * (mass.platform_kg * c.z + payload_kg * payload_com.z);
    for i in 0..4 {
        let s = platform_anchor(m, p, i) - base_anchor(m, i);
        let leg_com = base_anchor(m, i) + s.normalize() * mass.leg_com_from_base_m;
        energy += GRAVITY_M_S2 * mass.leg_kg * leg_com.z;
    }
    energy
}

#[test]
fn holding_forces_balance_gravity_by_virtual_work() {
    // For every direction of motion, the rods' work equals the rise in potential energy:
    // Fᵀ·J·e_j = ∂V/∂q_j, with V computed from positions alone.
    let m = shipped();
    let payload = Payload::new(90.0, 1.8).unwrap();
    let h = 1e-6;
    for p in sample_poses() {
        let f = Vector4::from_row_slice(&m.static_forces(&p, &payload).unwrap());
        let work = m.jacobian(&p).transpose() * f;
        for j in 0..4 {
            let mut plus = p.q();
            let mut minus = p.q();
            plus[j] += h;
            minus[j] -= h;
            let dv = (potential_energy(&m, &Pose::from_q(&plus).unwrap(), 90.0)
                - potential_energy(&m, &Pose::from_q(&minus).unwrap(), 90.0))
                / (2.0 * h);
            assert!(
                (work[j] - dv).abs() < 1e-4 * (1.0 + dv.abs()),
                "{p:?} q{j}: {} vs {dv}",
                work[j]
            );
        }
    }
}

#[test]
fn rods_push_to_hold_a_person_and_stay_within_the_rating() {
    let m = shipped();
    let payload = Payload::new(90.0, 1.88).unwrap();
    let f = m.static_forces(&m.home(), &payload).unwrap();
    let total: f64 = f.iter().sum();
    assert!(total > 0.0, "{f:?}");
    assert!(m.force_violations(&f).is_empty(), "{f:?}");
    // Mirror symmetry of legs 2 and 4 carries over to their forces.
    assert!((f[1] - f[3]).abs() < 1e-6, "{f:?}");
}

#[test]
fn a_force_beyond_the_rating_is_a_violation() {
    let m = shipped();
    let v = m.force_violations(&[100.0, -2600.0, 2500.0, 0.0]);
    assert_eq!(v.len(), 1);
    assert_eq!(v[0].leg(), Some(2));
    assert_eq!(v[0].constraint(), "rod_force_max_n");
}

/// Kinetic energy from positions alone: velocities by central differences of a trajectory.
fn kinetic_energy(m: &Mechanism, traj: &dyn Fn(f64) -> Pose, t: f64, payload: (f64, f64)) -> f64 {
    let mass = &m.params().mass;
    let h = 1e-5;
    let (pm, pp) = (traj(t - h), traj(t + h));
    let p = traj(t);
    let vel = |f: &dyn Fn(&Pose) -> Vector3<f64>| (f(&pp) - f(&pm)) / (2.0 * h);
    // ω× = Ṙ·Rᵀ.
    let r_dot = (rotation(&pp) - rotation(&pm)) / (2.0 * h);
    let w = r_dot * rotation(&p).transpose();
    let omega = Vector3::new(w[(2, 1)], w[(0, 2)], w[(1, 0)]);
    let r = rotation(&p);
    let platform_inertia =
        r * Matrix3::from_diagonal(&Vector3::from(mass.platform_inertia_kg_m2)) * r.transpose();
    let (payload_kg, height_m) = payload;
    let i_rod = payload_kg * height_m * height_m / 12.0;
    let payload_inertia =
        r * Matrix3::from_diagonal(&Vector3::new(0.0, i_rod, i_rod)) * r.transpose();
    let v_centre = vel(&|q| centre(m, q));
    let v_payload = vel(&|q| centre(m, q) + rotation(q) * Vector3::from(mass.payload_com_m));
    let mut energy = 0.5 * mass.platform_kg * v_centre.norm_squared()
        + 0.5 * omega.dot(&(platform_inertia * omega))
        + 0.5 * payload_kg * v_payload.norm_squared()
        + 0.5 * omega.dot(&(payload_inertia * omega));
    for i in 0..4 {
        let v_leg = vel(&|q| {
            let s = platform_anchor(m, q, i) - base_anchor(m, i);
            base_anchor(m, i) + s.normalize() * mass.leg_com_from_base_m
        });
        energy += 0.5 * mass.leg_kg * v_leg.norm_squared();
    }
    energy
}

#[test]
fn inverse_dynamics_balances_power_along_a_trajectory() {
    // The rods' power Σ Fᵢ·ρ̇ᵢ equals d/dt (kinetic + potential energy): the joints do no work.
    // Kinetic energy comes from finite differences of positions, so this checks the model's
    // accelerations, inertias and Jacobians independently.
    let m = shipped();
    let (payload_kg, height_m) = (80.0, 1.75);
    let payload = Payload::new(payload_kg, height_m).unwrap();
    let w = 2.0; // rad/s: brisk, so inertia matters
    let q_of = |t: f64| {
        Vector4::new(
            0.05 * (w * t).sin(),
            0.46 + 0.04 * (1.3 * w * t).cos(),
            0.10 * (0.7 * w * t).sin(),
            0.12 * (0.9 * w * t).cos(),
        )
    };
    let qd_of = |t: f64| {
        Vector4::new(
            0.05 * w * (w * t).cos(),
            -0.04 * 1.3 * w * (1.3 * w * t).sin(),
            0.10 * 0.7 * w * (0.7 * w * t).cos(),
            -0.12 * 0.9 * w * (0.9 * w * t).sin(),
        )
    };
    let qdd_of = |t: f64| {
        Vector4::new(
            -0.05 * w * w * (w * t).sin(),
            -0.04 * 1.69 * w * w * (1.3 * w * t).cos(),
            -0.10 * 0.49 * w * w * (0.7 * w * t).sin(),
            -0.12 * 0.81 * w * w * (0.9 * w * t).cos(),
        )
    };
    let traj = |t: f64| Pose::from_q(&q_of(t)).unwrap();
    let energy = |t: f64| {
        kinetic_energy(&m, &traj, t, (payload_kg, height_m))
            + potential_energy(&m, &traj(t), payload_kg)
    };
    let mut inertia_mattered = false;
    for k in 0..8 {
        let t = 0.37 * k as f64;
        let state = MotionState {
            pose: traj(t),
            velocity: qd_of(t),
            acceleration: qdd_of(t),
        };
        let f = m.inverse_dynamics(&state, &payload).unwrap();
        let rho_dot = m.rod_speeds_m_s(&state.pose, &state.velocity);
        let power: f64 = (0..4).map(|i| f[i] * rho_dot[i]).sum();
        let h = 1e-3;
        let de_dt = (energy(t + h) - energy(t - h)) / (2.0 * h);
        assert!(
            (power - de_dt).abs() < 1e-3 * (1.0 + de_dt.abs()),
            "t={t}: {power} vs {de_dt}"
        );
        let fs = m.static_forces(&state.pose, &payload).unwrap();
        let static_power: f64 = (0..4).map(|i| fs[i] * rho_dot[i]).sum();
        if (static_power - de_dt).abs() > 0.05 * (1.0 + de_dt.abs()) {
            inertia_mattered = true;
        }
    }
    assert!(
        inertia_mattered,
        "the trajectory is too slow to test the inertial terms"
    );
}

// --- A moving base: a second formulation ---------------------------------------------------------

/// vee of a skew-symmetric matrix.
fn vee(w: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(w[(2, 1)], w[(0, 2)], w[(1, 0)])
}

fn rz(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// A body's centre of mass relative to the base, as a function of the pose.
type BodyPosition<'a> = Box<dyn Fn(&Pose) -> Vector3<f64> + 'a>;

#[test]
fn a_moving_base_matches_finite_differences_of_floor_frame_positions() {
    // The second formulation: every body's position and orientation in the floor frame from the
    // design note's geometry (restated above) carried by the base's own motion, accelerations and
    // angular rates by finite differences in time, virtual displacements by finite differences
    // in q, and d'Alembert's principle in the floor frame. Nothing here uses the model's rotating
    // frame terms.
    let m = shipped();
    let mass = m.params().mass.clone();
    let (payload_kg, height_m) = (85.0, 1.80);
    let com_offset = [0.02, -0.01, 0.015];
    let payload = Payload::new(payload_kg, height_m)
        .unwrap()
        .with_com_offset(com_offset);
    let w = 1.7;
    let q_of = |t: f64| {
        Vector4::new(
            0.04 * (w * t).sin(),
            0.46 + 0.03 * (1.3 * w * t).cos(),
            0.12 + 0.08 * (0.7 * w * t).sin(),
            0.10 * (0.9 * w * t).cos(),
        )
    };
    let qd_of = |t: f64| {
        Vector4::new(
            0.04 * w * (w * t).cos(),
            -0.03 * 1.3 * w * (1.3 * w * t).sin(),
            0.08 * 0.7 * w * (0.7 * w * t).cos(),
            -0.10 * 0.9 * w * (0.9 * w * t).sin(),
        )
    };
    let qdd_of = |t: f64| {
        Vector4::new(
            -0.04 * w * w * (w * t).sin(),
            -0.03 * 1.69 * w * w * (1.3 * w * t).cos(),
            -0.08 * 0.49 * w * w * (0.7 * w * t).sin(),
            -0.10 * 0.81 * w * w * (0.9 * w * t).cos(),
        )
    };
    // The base: a braking chassis with a vibrating lift, slewing back and forth.
    let (a_chassis, v_amp, v_hz) = (-0.5, 1.0, 3.0);
    let omega_v = std::f64::consts::TAU * v_hz;
    let base_at = |t: f64| {
        Vector3::new(
            0.3 * t + 0.5 * a_chassis * t * t,
            0.0,
            0.2 - v_amp / (omega_v * omega_v) * (omega_v * t).sin(),
        )
    };
    let (slew_amp, slew_w) = (0.4, 0.8);
    let slew_at = |t: f64| slew_amp * (slew_w * t).sin();
    let pose_at = |t: f64| Pose::from_q(&q_of(t)).unwrap();
    let to_floor = |t: f64, r: Vector3<f64>| base_at(t) + rz(slew_at(t)) * r;

    // Positions relative to the base, from the restated geometry.
    let payload_com = |p: &Pose| {
        centre(&m, p)
            + rotation(p) * (Vector3::from(mass.payload_com_m) + Vector3::from(com_offset))
    };
    let leg_com = |p: &Pose, i: usize| {
        let s = platform_anchor(&m, p, i) - base_anchor(&m, i);
        base_anchor(&m, i) + s.normalize() * mass.leg_com_from_base_m
    };
    let bodies: Vec<(f64, BodyPosition<'_>)> = {
        let mut b: Vec<(f64, BodyPosition<'_>)> = vec![
            (mass.platform_kg, Box::new(|p: &Pose| centre(&m, p))),
            (payload_kg, Box::new(payload_com)),
        ];
        for i in 0..4 {
            b.push((mass.leg_kg, Box::new(move |p: &Pose| leg_com(p, i))));
        }
        b
    };
    let floor_rotation = |t: f64| rz(slew_at(t)) * rotation(&pose_at(t));
    let ht = 1e-4;
    let omega_floor = |t: f64| {
        let h = 1e-6;
        let r_dot = (floor_rotation(t + h) - floor_rotation(t - h)) / (2.0 * h);
        vee(&(r_dot * floor_rotation(t).transpose()))
    };
    let i_rod = payload_kg * height_m * height_m / 12.0;
    let inertias = [
        Matrix3::from_diagonal(&Vector3::from(mass.platform_inertia_kg_m2)),
        Matrix3::from_diagonal(&Vector3::new(0.0, i_rod, i_rod)),
    ];
    let gravity = Vector3::new(0.0, 0.0, -GRAVITY_M_S2);
    let mut base_mattered = false;
    for k in 0..6 {
        let t = 0.41 * k as f64 + 0.13;
        let p = pose_at(t);
        let rb = rz(slew_at(t));
        let hq = 1e-6;
        let shifted = |j: usize, d: f64| {
            let mut q = p.q();
            q[j] += d;
            Pose::from_q(&q).unwrap()
        };
        // Generalised load Q_j and the rods' Jacobian, all by differences.
        let mut load = Vector4::zeros();
        let mut jac = nalgebra::Matrix4::zeros();
        for j in 0..4 {
            let (pp, pm) = (shifted(j, hq), shifted(j, -hq));
            let (rp, rm) = (rods(&m, &pp), rods(&m, &pm));
            for i in 0..4 {
                jac[(i, j)] = (rp[i] - rm[i]) / (2.0 * hq);
            }
            for (mass_b, at) in &bodies {
                let dx = rb * (at(&pp) - at(&pm)) / (2.0 * hq);
                let x = |tt: f64| to_floor(tt, at(&pose_at(tt)));
                let a = (x(t + ht) - x(t) * 2.0 + x(t - ht)) / (ht * ht);
                load[j] += mass_b * (gravity - a).dot(&dx);
            }
            let dtheta = rb
                * vee(&((rotation(&pp) - rotation(&pm)) / (2.0 * hq) * rotation(&p).transpose()));
            let om = omega_floor(t);
            let om_dot = (omega_floor(t + ht) - omega_floor(t - ht)) / (2.0 * ht);
            for inertia in &inertias {
                let i_w = floor_rotation(t) * inertia * floor_rotation(t).transpose();
                let moment = -(i_w * om_dot) - om.cross(&(i_w * om));
                load[j] += moment.dot(&dtheta);
            }
        }
        let expected = jac.transpose().lu().solve(&(-load)).unwrap();
        // The model, told the base's motion.
        let base_acc = (base_at(t + ht) - base_at(t) * 2.0 + base_at(t - ht)) / (ht * ht);
        let slew_rate = slew_amp * slew_w * (slew_w * t).cos();
        let slew_acc = -slew_amp * slew_w * slew_w * (slew_w * t).sin();
        let base = BaseMotion::of_axes(base_acc.x, base_acc.z, slew_at(t), slew_rate, slew_acc);
        let state = MotionState {
            pose: p,
            velocity: qd_of(t),
            acceleration: qdd_of(t),
        };
        let f = m.inverse_dynamics_on(&state, &payload, &base).unwrap();
        let scale = f.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        for i in 0..4 {
            assert!(
                (f[i] - expected[i]).abs() < 2e-4 * scale + 0.05,
                "t={t} rod {}: model {} vs differences {}",
                i + 1,
                f[i],
                expected[i]
            );
        }
        let fixed = m.inverse_dynamics(&state, &payload).unwrap();
        if (0..4).any(|i| (fixed[i] - f[i]).abs() > 0.01 * scale) {
            base_mattered = true;
        }
    }
    assert!(base_mattered, "the base's motion is too gentle to test");
}

#[test]
fn holding_forces_give_back_the_carried_mass_wherever_its_centre_of_mass() {
    let m = shipped();
    for p in sample_poses() {
        for kg in [50.0, 72.5, 99.0] {
            for offset in [[0.0; 3], [0.03, -0.01, 0.02], [-0.03, 0.01, -0.02]] {
                let payload = Payload::new(kg, 1.7).unwrap().with_com_offset(offset);
                let f = m.static_forces(&p, &payload).unwrap();
                let back = m.payload_mass_from_forces_kg(&p, &f).unwrap();
                assert!((back - kg).abs() < 1e-9, "{p:?} {offset:?}: {back} vs {kg}");
            }
        }
    }
}

// --- The singularity guard of statics and dynamics ----------------------------------------------

/// A 4×4 matrix with these singular values, turned by two fixed orthogonal matrices so that it is
/// full (the guard must not rely on a diagonal).
fn with_singular_values(sv: [f64; 4]) -> Matrix4<f64> {
    let u = Matrix4::new(
        2.0, -1.0, 0.5, 3.0, 1.0, 4.0, -2.0, 0.0, 0.3, 1.0, 5.0, -1.0, -2.0, 0.5, 1.0, 6.0,
    )
    .qr()
    .q();
    let v = Matrix4::new(
        1.0, 2.0, 0.0, -1.0, -3.0, 1.0, 2.0, 0.5, 0.0, -1.0, 4.0, 2.0, 1.0, 0.0, -2.0, 3.0,
    )
    .qr()
    .q();
    u * Matrix4::from_diagonal(&nalgebra::Vector4::from(sv)) * v.transpose()
}

#[test]
fn the_singularity_guard_refuses_exactly_where_the_condition_number_is_over_its_bound() {
    // κ₂ = 1/σmin here. The shares straddle the bound closely on both sides, and cover the band
    // from a quarter of the bound up, where κ_F exceeds the fast path's threshold but κ₂ does not,
    // so that the SVD has to decide.
    let shares = [
        1e-6, 1e-3, 0.1, 0.25, 0.4, 0.5, 0.6, 0.9, 0.999, 0.99999, 1.00001, 1.001, 1.5, 4.0, 1e3,
    ];
    for share in shares {
        let kappa = SINGULAR_CONDITION * share;
        let j = with_singular_values([1.0, 0.6, 0.2, 1.0 / kappa]);
        let svd = condition_number(&j);
        // The construction rounds: near 1e11 its κ₂ is off by parts in 1e5.
        assert!((svd - kappa).abs() / kappa < 1e-3, "{svd} for {kappa}");
        let verdict = singularity_guard(&j);
        assert_eq!(verdict.is_ok(), svd <= SINGULAR_CONDITION, "κ₂ {svd}");
        assert_eq!(verdict.is_ok(), share < 1.0, "κ₂ {svd}");
        if let Err(MechanismError::Singular { condition_number }) = verdict {
            assert_eq!(condition_number, svd, "the refusal reports the SVD figure");
        }
    }
    // Exactly singular, and not a number at all: refused.
    for j in [
        with_singular_values([1.0, 0.5, 0.2, 0.0]),
        Matrix4::from_element(f64::NAN),
    ] {
        assert!(
            matches!(singularity_guard(&j), Err(MechanismError::Singular { condition_number }) if !(condition_number <= SINGULAR_CONDITION)),
            "{j}"
        );
    }
}

#[test]
fn statics_refuse_a_nearly_radial_layout_exactly_when_its_condition_number_is_over_the_bound() {
    // Skew ψ → 0 turns the shipped layout into the paper's singular radial one, so the condition
    // number at home grows without bound as ψ shrinks: statics must answer while it is within
    // SINGULAR_CONDITION and refuse from there on.
    let payload = Payload::new(90.0, 1.8).unwrap();
    let (mut answered, mut refused) = (0, 0);
    for exponent in 0..=14 {
        let skew_deg = 10f64.powi(-exponent);
        let m = with(|p| p.geometry.skew_rad = skew_deg.to_radians());
        let kappa = m.analyse(&m.home()).condition_number;
        let forces = m.static_forces(&m.home(), &payload);
        let dynamics = m.inverse_dynamics(&MotionState::at_rest(m.home()), &payload);
        if kappa <= SINGULAR_CONDITION {
            assert!(forces.is_ok(), "ψ {skew_deg}°, κ {kappa}: {forces:?}");
            assert!(dynamics.is_ok(), "ψ {skew_deg}°, κ {kappa}: {dynamics:?}");
            answered += 1;
        } else {
            assert!(
                matches!(forces, Err(MechanismError::Singular { .. })),
                "ψ {skew_deg}°, κ {kappa}: {forces:?}"
            );
            assert!(
                matches!(dynamics, Err(MechanismError::Singular { .. })),
                "ψ {skew_deg}°, κ {kappa}: {dynamics:?}"
            );
            refused += 1;
        }
    }
    assert!(
        answered > 0 && refused > 0,
        "{answered} answered, {refused} refused"
    );
}

// --- The cheaper forms of the per-tick computations ---------------------------------------------

/// A small deterministic generator (xorshift64*), so that the draws below are the same on every run.
struct Draws(u64);

impl Draws {
    /// A uniform draw from [lo, hi).
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let bits = self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11;
        lo + (hi - lo) * (bits as f64 / (1u64 << 53) as f64)
    }
}

/// Poses drawn over and beyond the usable workspace: every rod and joint limit is crossed.
fn drawn_poses(count: usize) -> Vec<Pose> {
    let mut d = Draws(0x9e37_79b9_7f4a_7c15);
    (0..count)
        .map(|_| {
            let (x, z) = (d.uniform(-0.3, 0.3), d.uniform(0.2, 0.8));
            let (pitch, yaw) = (d.uniform(-40.0, 40.0), d.uniform(-30.0, 30.0));
            pose(x, z, pitch, yaw)
        })
        .collect()
}

#[test]
fn the_joint_angles_are_libms_atan2_of_the_cross_and_dot_products() {
    // The angle through one `atan` of a bounded ratio, against libm's correctly rounded `atan2`,
    // over the whole half plane and near every branch edge (0°, 45°, 90°, 135°, 180°).
    let mut d = Draws(7);
    let mut cases: Vec<(f64, f64)> = (0..200_000)
        .map(|_| {
            let theta = d.uniform(0.0, std::f64::consts::PI);
            let r = 10f64.powf(d.uniform(-6.0, 3.0));
            (r * theta.sin().abs(), r * theta.cos())
        })
        .collect();
    for edge in [0.0_f64, 45.0, 90.0, 135.0, 180.0] {
        for k in -50..=50 {
            let theta = edge.to_radians() + k as f64 * 1e-15;
            if (0.0..=std::f64::consts::PI).contains(&theta) {
                cases.push((theta.sin().abs(), theta.cos()));
            }
        }
    }
    cases.extend([
        (1e-300, 1.0),
        (1.0, 1e-300),
        (1e-300, -1.0),
        (0.0, 2.0),
        (0.0, -2.0),
    ]);
    for &(y, x) in &cases {
        let want = y.atan2(x);
        let got = angle_of(y, x);
        assert!(
            (got - want).abs() <= 2.0 * f64::EPSILON * want.abs().max(f64::MIN_POSITIVE),
            "angle_of({y:e}, {x:e}) = {got:e}, atan2 {want:e}"
        );
    }
    assert_eq!(angle_of(0.0, 0.0), 0.0);
    assert!(angle_of(f64::NAN, 1.0).is_nan() && angle_of(1.0, f64::NAN).is_nan());
    // Inverse kinematics computes its eight angles side by side, lane by lane without branches,
    // from the squared sine-like parts: each must be what `angle_of` gives, bit for bit, here
    // and at zero, at infinity and for NaN.
    cases.extend([
        (0.0, 0.0),
        (0.0, -0.0),
        (f64::NAN, 1.0),
        (1.0, f64::NAN),
        (f64::INFINITY, 1.0),
    ]);
    cases.resize(cases.len().div_ceil(8) * 8, (0.5, 0.5));
    for chunk in cases.chunks_exact(8) {
        let squared: [f64; 8] = std::array::from_fn(|k| chunk[k].0 * chunk[k].0);
        let dot: [f64; 8] = std::array::from_fn(|k| chunk[k].1);
        let got = angles_of_squared(&squared, &dot);
        for k in 0..8 {
            let want = angle_of(squared[k].sqrt(), dot[k]);
            assert!(
                got[k].to_bits() == want.to_bits() || (got[k].is_nan() && want.is_nan()),
                "({:e}, {:e}): {:e} vs {want:e}",
                squared[k],
                dot[k],
                got[k]
            );
        }
    }
}

/// Each joint angle of inverse kinematics at `p` beside this file's own statement of it: libm's
/// `atan2` of the cross and dot products of the rod vector and the joint's neutral.
fn joint_angles_and_the_design_notes(m: &Mechanism, p: &Pose) -> Vec<(f64, f64)> {
    let legs = m.inverse_kinematics(p);
    let home = m.home();
    let mut pairs = Vec::new();
    for i in 0..4 {
        let now = platform_anchor(m, p, i) - base_anchor(m, i);
        let neutral = (platform_anchor(m, &home, i) - base_anchor(m, i)).normalize();
        for (got, n) in [
            (legs.u_joint_rad[i], neutral),
            (legs.s_joint_rad[i], rotation(p) * neutral),
        ] {
            pairs.push((got, now.cross(&n).norm().atan2(now.dot(&n))));
        }
    }
    pairs
}

#[test]
fn joint_angles_keep_their_precision_next_to_neutral() {
    // A micrometre and a microradian from home the joints are bent by about a microradian;
    // the angles must keep (nearly) all their digits there, which an arccosine would not.
    let m = shipped();
    let p = Pose::new(1e-6, m.home().z_m() + 1e-6, 1e-6, -1e-6).unwrap();
    for (got, want) in joint_angles_and_the_design_notes(&m, &p) {
        assert!(want > 1e-8 && want < 1e-5, "{want}");
        assert!((got - want).abs() / want < 1e-9, "{got:e} vs {want:e}");
    }
}

#[test]
fn the_joint_check_without_angles_agrees_with_the_angles() {
    // `is_reachable` compares the joints with the limit's cosine and computes no angle; it must
    // accept exactly what `analyse` accepts, and `analyse` must flag exactly the joints whose
    // reported angle is beyond the limit.
    let m = shipped();
    let max_deg = m.params().limits.joint_max_deg;
    let (mut reachable, mut joint_limited) = (0, 0);
    for p in drawn_poses(20_000) {
        let a = m.analyse(&p);
        assert_eq!(
            m.is_reachable(&p),
            a.within_limits(),
            "{p:?}: {:?}",
            a.violations
        );
        reachable += usize::from(a.within_limits());
        for i in 0..4 {
            for (angle, is_u) in [
                (a.legs.u_joint_rad[i], true),
                (a.legs.s_joint_rad[i], false),
            ] {
                let flagged = a.violations.iter().any(|v| match *v {
                    Violation::UJointAngle { leg, angle_deg, .. } if is_u && leg == i + 1 => {
                        assert_eq!(angle_deg, angle.to_degrees());
                        true
                    }
                    Violation::SJointAngle { leg, angle_deg, .. } if !is_u && leg == i + 1 => {
                        assert_eq!(angle_deg, angle.to_degrees());
                        true
                    }
                    _ => false,
                });
                // Away from the limit's last few ulps the two forms must agree.
                let margin = (angle.to_degrees() - max_deg).abs();
                if margin > 1e-9 {
                    assert_eq!(flagged, angle.to_degrees() > max_deg, "{p:?} leg {i}");
                }
                joint_limited += usize::from(flagged);
            }
        }
    }
    // The draws cross the joint limit often and leave some poses reachable.
    assert!(
        reachable > 100 && joint_limited > 1000,
        "{reachable} {joint_limited}"
    );
}

#[test]
fn the_eigenvalue_condition_number_matches_the_svd() {
    // Over random poses (reachable or not) and near the paper's singular radial layout, the
    // Jacobi route agrees with the SVD to a relative 1e-9 wherever it is used, and leaves
    // everything from 1e3 up to the SVD itself; and so does the model's own condition number
    // (`analyse`'s), whose solve starts from the home pose's eigenbasis (each layout its own),
    // which agrees with the solve from J to 1e-11.
    let mut checked = 0;
    let mut compare = |m: &Mechanism, j: &Matrix4<f64>| {
        let svd = conditioning::svd_condition_number(j);
        let got = condition_number(j);
        let warm = m.condition_number(j);
        if svd <= 900.0 {
            let eig = conditioning::condition_number_by_eigenvalues(j).expect("settles");
            assert!((eig - svd).abs() / svd < 1e-9, "{eig} vs {svd}");
            assert_eq!(got, eig);
            assert!((warm - eig).abs() / eig < 1e-11, "{warm} vs {eig}");
            checked += 1;
        } else if svd > 1.1e3 {
            assert_eq!(got, svd, "the SVD decides beyond 1e3");
            assert_eq!(warm, svd, "the SVD decides beyond 1e3");
        } else {
            for kappa in [got, warm] {
                assert!((kappa - svd).abs() / svd < 1e-9, "{kappa} vs {svd}");
            }
        }
    };
    let m = shipped();
    for p in drawn_poses(20_000) {
        let a = m.analyse(&p);
        assert_eq!(a.condition_number, m.condition_number(&a.jacobian));
        compare(&m, &a.jacobian);
    }
    for exponent in 0..=14 {
        let radial = with(|p| p.geometry.skew_rad = 10f64.powi(-exponent).to_radians());
        for p in drawn_poses(200) {
            compare(&radial, &radial.jacobian(&p));
        }
        compare(&radial, &radial.jacobian(&radial.home()));
    }
    for share in [1e-8, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1.0] {
        compare(
            &m,
            &with_singular_values([1.0, 0.6, 0.2, 1.0 / (SINGULAR_CONDITION * share)]),
        );
    }
    compare(&m, &Matrix4::identity());
    assert!(checked > 10_000, "{checked}");
    // Singular up to the construction's rounding: refused by the SVD's figure, as before.
    let singular = with_singular_values([1.0, 0.5, 0.2, 0.0]);
    assert!(condition_number(&singular) > SINGULAR_CONDITION);
    assert_eq!(
        condition_number(&singular),
        conditioning::svd_condition_number(&singular)
    );
}

#[test]
fn rod_lengths_alone_are_the_inverse_kinematics_rods() {
    let m = shipped();
    for p in drawn_poses(1000) {
        assert_eq!(m.rod_lengths_m(&p), m.inverse_kinematics(&p).rod_lengths_m);
    }
}

#[test]
fn joint_angles_match_the_design_note_over_the_workspace_and_beyond() {
    // The eight angles of inverse kinematics, from the model's shared geometry and side-by-side
    // arctangents, against this file's own statement of the geometry through libm's `atan2`.
    let m = shipped();
    for p in drawn_poses(5000) {
        for (got, want) in joint_angles_and_the_design_notes(&m, &p) {
            assert!((got - want).abs() < 1e-13, "{p:?}: {got} vs {want}");
        }
    }
}

#[test]
fn a_small_jacobi_rotation_is_the_exact_formulas() {
    // Below SMALL_ROTATION the solve takes tan φ = a_pq/d and cos φ = 1 without square roots;
    // the exact formula must give the very same numbers there.
    let mut d = Draws(17);
    let mut small = 0;
    for _ in 0..200_000 {
        let sign = if d.uniform(-1.0, 1.0) < 0.0 {
            -1.0
        } else {
            1.0
        };
        let diff = sign * 10f64.powf(d.uniform(-8.0, 3.0));
        let apq = diff * d.uniform(-1.0, 1.0) * 10f64.powf(d.uniform(-20.0, -7.0));
        let e = 2.0 * apq;
        if apq != 0.0 && e * e < conditioning::SMALL_ROTATION * (diff * diff) {
            let (t, c) = conditioning::exact_rotation(diff, e);
            assert_eq!(c, 1.0, "d {diff:e}, a_pq {apq:e}");
            assert_eq!(t, apq / diff, "d {diff:e}, a_pq {apq:e}");
            small += 1;
        }
    }
    assert!(small > 50_000, "{small}");
}

#[test]
fn the_home_basis_saves_rotations_over_the_workspace() {
    // Why the model turns J by the home pose's eigenvectors: over the poses within limits the
    // solve needs fewer rounds of Jacobi rotations in all, and at the most no more, than from J
    // itself.
    let m = shipped();
    let (mut warm_total, mut cold_total, mut poses) = (0, 0, 0);
    let (mut warm_most, mut cold_most) = (0, 0);
    for p in drawn_poses(20_000) {
        let a = m.analyse(&p);
        if !a.within_limits() {
            continue;
        }
        let (warm_kappa, warm) = conditioning::jacobi(&m.conditioning.turned(&a.jacobian));
        let (cold_kappa, cold) = conditioning::jacobi(&a.jacobian);
        assert!(warm_kappa.is_some() && cold_kappa.is_some(), "{p:?}");
        warm_most = warm_most.max(warm);
        cold_most = cold_most.max(cold);
        warm_total += warm;
        cold_total += cold;
        poses += 1;
    }
    assert!(poses > 100, "{poses}");
    assert!(
        warm_total < cold_total,
        "{warm_total} vs {cold_total} rounds over {poses} poses"
    );
    assert!(
        warm_most <= cold_most,
        "at most {warm_most} rounds warm, {cold_most} cold"
    );
}
