//! Micro-benchmarks of what the control loop computes every tick, and of the workspace map
//! (`cargo bench -p robot-core --bench per_tick`; figures and targets in docs/PERFORMANCE.md):
//!
//! - inverse kinematics with the joint angles, and the rod lengths alone (what the engine's
//!   setpoints, the planner and the simulated robot ask for); the Jacobian; `analyse` (both plus
//!   the condition number and the limit check); the condition number alone, as the model computes
//!   it (its solve started from the home pose's eigenbasis);
//! - beside them, references for the ratios: inverse kinematics as it first was (the general
//!   rotation products and libm's `atan2`), the condition number's solve started from J itself,
//!   and nalgebra's SVD, which gave it first; so that each change's speed-up is measured in the
//!   same run, under the same load (on a shared machine the ratios hold where absolute figures
//!   move by 2×);
//! - quasi-static holding forces and inverse dynamics with a moving base, with the person carried;
//! - forward kinematics from the previous tick's pose (one millimetre and a tenth of a degree
//!   away, what the loop's estimator and the simulated robot do);
//! - one `Engine::tick` of a transfer under way on the simulated robot (the simulated devices are
//!   read and written outside the timed part);
//! - the sagittal workspace map on a 5 mm grid at 7 pitches across the comfort band, one thread.

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};
use robot_core::config::{MechanismParams, RobotParams};
use robot_core::control::{Command, CommandEnvelope, Engine, EngineConfig, Phase};
use robot_core::hardware::sim::{Scenario, simulated_backend};
use robot_core::hardware::{ActuatorFrame, Hardware, SensorFrame};
use robot_core::mechanism::{
    BaseMotion, LEGS, LegSolution, MotionState, Payload, condition_number,
};
use robot_core::plan::{Patient, Plan, Planner, Surface, SurfaceKind, TransferRequest};
use robot_core::units::rad_from_deg;
use robot_core::workspace::{band_body_angles_rad, sagittal_regions};
use robot_core::{Mechanism, Pose};
use std::hint::black_box;
use std::time::{Duration, Instant};

/// The grid step of the workspace map the target is set for, m.
const WORKSPACE_STEP_M: f64 = 0.005;
/// Pitches the workspace map is drawn at.
const WORKSPACE_PITCHES: usize = 7;

/// A pose inside the usable workspace, pitched and yawed so that no term vanishes.
fn working_pose() -> Pose {
    Pose::from_degrees(0.05, 0.47, 8.0, 3.0).expect("a valid pose")
}

/// Inverse kinematics as it was computed before the per-tick work (the ratio's reference): the
/// rotation as a product of two general 3×3 matrices, every rod normalised, and each joint angle
/// through libm's correctly rounded `atan2` of a cross-product norm and a dot product.
struct OldInverseKinematics {
    base_radius_m: f64,
    base_anchors: [Vector3<f64>; LEGS],
    platform_anchors: [Vector3<f64>; LEGS],
    neutral: [Vector3<f64>; LEGS],
}

impl OldInverseKinematics {
    fn new(m: &Mechanism) -> Self {
        let g = &m.params().geometry;
        let l = g.base_radius_m;
        let base_anchors = [
            Vector3::new(l, 0.0, 0.0),
            Vector3::new(0.0, l, 0.0),
            Vector3::new(-l, 0.0, 0.0),
            Vector3::new(0.0, -l, 0.0),
        ];
        let quarter = std::f64::consts::FRAC_PI_2;
        let psi = g.skew_rad;
        let thetas = [0.0, quarter + psi, 2.0 * quarter, 3.0 * quarter - psi];
        let platform_anchors =
            thetas.map(|t| Vector3::new(t.cos(), t.sin(), 0.0) * g.platform_radius_m);
        let p = Vector3::new(0.0, 0.0, g.home_height_m);
        let neutral =
            std::array::from_fn(|i| (p + platform_anchors[i] - base_anchors[i]).normalize());
        Self {
            base_radius_m: l,
            base_anchors,
            platform_anchors,
            neutral,
        }
    }

    fn inverse_kinematics(&self, pose: &Pose) -> LegSolution {
        let (sb, cb) = pose.pitch_rad().sin_cos();
        let (sg, cg) = pose.yaw_rad().sin_cos();
        let rz = Matrix3::new(cg, -sg, 0.0, sg, cg, 0.0, 0.0, 0.0, 1.0);
        let ry = Matrix3::new(cb, 0.0, sb, 0.0, 1.0, 0.0, -sb, 0.0, cb);
        let rotation = rz * ry;
        let position = Vector3::new(
            pose.x_m(),
            (pose.x_m() - self.base_radius_m) * (sg / cg),
            pose.z_m(),
        );
        let rod_vectors: [Vector3<f64>; LEGS] = std::array::from_fn(|i| {
            position + rotation * self.platform_anchors[i] - self.base_anchors[i]
        });
        let rod_lengths_m = rod_vectors.map(|s| s.norm());
        let units: [Vector3<f64>; LEGS] =
            std::array::from_fn(|i| rod_vectors[i] / rod_lengths_m[i]);
        let angle = |a: &Vector3<f64>, b: &Vector3<f64>| a.cross(b).norm().atan2(a.dot(b));
        LegSolution {
            rod_lengths_m,
            u_joint_rad: std::array::from_fn(|i| angle(&units[i], &self.neutral[i])),
            s_joint_rad: std::array::from_fn(|i| angle(&units[i], &(rotation * self.neutral[i]))),
        }
    }
}

/// The condition number as it was first computed (the ratio's reference): nalgebra's SVD.
fn svd_condition_number(j: &Matrix4<f64>) -> f64 {
    let sv = j.singular_values();
    let (max, min) = (sv.max(), sv.min());
    if min > 0.0 { max / min } else { f64::INFINITY }
}

fn mechanism(c: &mut Criterion) {
    let m = Mechanism::new(MechanismParams::shipped());
    let pose = working_pose();
    let payload = Payload::new(78.0, 1.75).expect("a valid payload");
    let state = MotionState {
        pose,
        velocity: Vector4::new(0.05, -0.03, 0.1, 0.02),
        acceleration: Vector4::new(0.2, 0.1, -0.3, 0.05),
    };
    let base = BaseMotion::of_axes(0.3, 0.1, 0.2, 0.1, 0.05);
    let rods = m.inverse_kinematics(&pose).rod_lengths_m;
    let near = Pose::new(
        pose.x_m() - 0.001,
        pose.z_m() + 0.001,
        pose.pitch_rad() - rad_from_deg(0.1),
        pose.yaw_rad() + rad_from_deg(0.1),
    )
    .expect("a valid pose");

    let old = OldInverseKinematics::new(&m);
    // The copy must compute what the model does, or the ratio means nothing.
    let (now, then) = (m.inverse_kinematics(&pose), old.inverse_kinematics(&pose));
    for i in 0..LEGS {
        assert!((now.rod_lengths_m[i] - then.rod_lengths_m[i]).abs() < 1e-15);
        assert!((now.u_joint_rad[i] - then.u_joint_rad[i]).abs() < 1e-15);
        assert!((now.s_joint_rad[i] - then.s_joint_rad[i]).abs() < 1e-15);
    }
    let jacobian = m.jacobian(&pose);
    for kappa in [m.condition_number(&jacobian), condition_number(&jacobian)] {
        assert!((kappa / svd_condition_number(&jacobian) - 1.0).abs() < 1e-12);
    }
    assert_eq!(m.rod_lengths_m(&pose), now.rod_lengths_m);

    let mut g = c.benchmark_group("mechanism");
    g.bench_function("inverse_kinematics", |b| {
        b.iter(|| m.inverse_kinematics(black_box(&pose)))
    });
    g.bench_function("inverse_kinematics (as it first was, for the ratio)", |b| {
        b.iter(|| old.inverse_kinematics(black_box(&pose)))
    });
    g.bench_function("rod_lengths_m (no joint angles)", |b| {
        b.iter(|| m.rod_lengths_m(black_box(&pose)))
    });
    g.bench_function("jacobian", |b| b.iter(|| m.jacobian(black_box(&pose))));
    g.bench_function("condition_number", |b| {
        b.iter(|| m.condition_number(black_box(&jacobian)))
    });
    g.bench_function(
        "condition_number (solve started from J, for the ratio)",
        |b| b.iter(|| condition_number(black_box(&jacobian))),
    );
    g.bench_function(
        "condition_number (SVD as it first was, for the ratio)",
        |b| b.iter(|| svd_condition_number(black_box(&jacobian))),
    );
    g.bench_function("analyse (with condition number)", |b| {
        b.iter(|| m.analyse(black_box(&pose)))
    });
    g.bench_function("static_forces", |b| {
        b.iter(|| m.static_forces(black_box(&pose), black_box(&payload)))
    });
    g.bench_function("inverse_dynamics (moving base)", |b| {
        b.iter(|| m.inverse_dynamics_on(black_box(&state), black_box(&payload), black_box(&base)))
    });
    g.bench_function("forward_kinematics (from the last tick)", |b| {
        b.iter(|| m.forward_kinematics(black_box(&rods), black_box(&near)))
    });
    g.finish();
}

/// An engine and the simulated robot it drives, a transfer under way.
struct Rig {
    engine: Engine,
    hardware: Hardware,
    frame: SensorFrame,
    out: ActuatorFrame,
    t_s: f64,
    dt_s: f64,
    /// The next command to hand the engine.
    pending: Option<Command>,
}

impl Rig {
    fn new(
        mechanism: &MechanismParams,
        robot: &RobotParams,
        planner: &Planner,
        plan: &Plan,
    ) -> Self {
        let start = planner.parked();
        let (mut hardware, sim) = simulated_backend(mechanism.clone(), robot.clone(), 3);
        sim.set_scenario(Scenario::from_plan(planner, plan));
        hardware.bring_up().expect("the simulated robot comes up");
        let engine = Engine::new(
            mechanism.clone(),
            robot.clone(),
            EngineConfig {
                rate_hz: robot.control.rate_hz,
                heartbeat_required: false,
            },
            start,
        );
        Self {
            out: *engine.last_command(),
            engine,
            hardware,
            frame: SensorFrame::new(robot.tactile.rows, robot.tactile.cols),
            t_s: 0.0,
            dt_s: 1.0 / robot.control.rate_hz,
            pending: Some(Command::Start(Box::new(plan.clone()))),
        }
    }

    /// One tick; returns the time the engine took.
    fn tick(&mut self) -> Duration {
        self.t_s += self.dt_s;
        self.hardware.read(self.t_s, &mut self.frame);
        let mut pending = self.pending.take();
        let mut commands = || {
            pending.take().map(|command| CommandEnvelope {
                command,
                reply: None,
            })
        };
        let started = Instant::now();
        black_box(
            self.engine
                .tick(&self.frame, &mut commands, &mut self.out, &mut |e| {
                    black_box(e);
                }),
        );
        let took = started.elapsed();
        self.hardware.write(self.t_s, &self.out);
        if self.engine.phase() == Phase::AwaitingSling {
            self.pending = Some(Command::ConfirmSling);
        }
        took
    }

    fn finished(&self) -> bool {
        !matches!(
            self.engine.phase(),
            Phase::Approach
                | Phase::AwaitingSling
                | Phase::Lift
                | Phase::SteadyTransport
                | Phase::Lower
        ) && self.pending.is_none()
    }
}

fn engine(c: &mut Criterion) {
    let mechanism = MechanismParams::shipped();
    let robot = RobotParams::shipped();
    let planner = Planner::new(mechanism.clone(), robot.clone());
    let request = TransferRequest::new(
        Patient::new(1750.0, 78.0, &robot).expect("a valid patient"),
        Surface::new(SurfaceKind::Chair, None, &robot, "from").expect("a valid surface"),
        Surface::new(SurfaceKind::Bed, None, &robot, "to").expect("a valid surface"),
        None,
        &robot,
    )
    .expect("a valid request");
    let plan = planner
        .plan(&request, &planner.parked())
        .expect("the shipped transfer plans");
    let mut rig = Rig::new(&mechanism, &robot, &planner, &plan);
    c.bench_function("engine/tick (transfer under way)", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                total += rig.tick();
                if rig.finished() {
                    rig = Rig::new(&mechanism, &robot, &planner, &plan);
                }
            }
            total
        })
    });
}

fn workspace(c: &mut Criterion) {
    let m = Mechanism::new(MechanismParams::shipped());
    let robot = RobotParams::shipped();
    let band = band_body_angles_rad(&robot);
    let (first, last) = (band[0], band[band.len() - 1]);
    let angles: Vec<f64> = (0..WORKSPACE_PITCHES)
        .map(|k| first + (last - first) * k as f64 / (WORKSPACE_PITCHES - 1) as f64)
        .collect();
    let mut g = c.benchmark_group("workspace");
    g.sample_size(10);
    g.bench_function("sagittal map, 5 mm, 7 pitches", |b| {
        b.iter(|| sagittal_regions(&m, &robot, black_box(&angles), WORKSPACE_STEP_M))
    });
    g.finish();
}

criterion_group!(benches, mechanism, engine, workspace);
criterion_main!(benches);
