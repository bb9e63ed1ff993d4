//! The plan's limit check: every sample of a segment, at `planner.check_step_ms`, against every
//! limit: rod stroke, joint angles and conditioning; rod speed and acceleration; rod forces from
//! inverse dynamics with the carried person; the other axes' travel and speed; the chassis speed
//! of the stage; the body-angle band in steady transport. Also the comfort governor's prediction.
//!
//! The rod forces are those of the moving base: the planned chassis, slide, lift and slewing
//! accelerations act on the spreader and its payload ([`BaseMotion`]), and so does the transport
//! vibration, checked at both extremes of its amplitude (`simulation.transport_vibration_m_s2`,
//! scaled by the chassis speed as the world scales it).

use super::Setpoint;
use super::motion::{pose, pose_velocity};
use super::{
    AXIS_NAMES, CHASSIS, LIFT, PITCH, Patient, PlanError, Planner, SLEW, SLIDE, Segment, Stage, Z,
};
use crate::mechanism::{BaseMotion, LEGS, MechanismError, MotionState, Payload, Pose};
use crate::tactile::{Contact, PressureMap, STATS_INTERVAL_S, TactileModel};
use crate::units;

/// A planned sample that breaks a limit.
#[derive(Debug, Clone, PartialEq)]
pub struct Infeasible {
    /// The limit's key in the parameter files (e.g. `rod_max_m`, `slide.travel_mm`).
    pub constraint: String,
    /// What broke it (e.g. `rod 2`, `slide`, `body angle`).
    pub subject: String,
    /// The stage.
    pub stage: Stage,
    /// The segment, in words.
    pub segment: &'static str,
    /// Time from the start of the motion, s.
    pub time_s: f64,
    /// The value, in `unit`.
    pub value: f64,
    /// The limit, in `unit`.
    pub limit: f64,
    /// The unit of value and limit.
    pub unit: &'static str,
}

impl std::fmt::Display for Infeasible {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Value and limit at four decimals can print the same ("0.6000 m breaks rod_max_m
        // (0.6000 m)"), which reads as a contradiction: say by how much, with enough digits.
        let side = if self.value > self.limit {
            "above"
        } else {
            "below"
        };
        write!(
            f,
            "infeasible plan: {} at {:.4} {} is {} {side} {} ({:.4} {}) at t = {:.2} s ({}: {})",
            self.subject,
            self.value,
            self.unit,
            self.margin(),
            self.constraint,
            self.limit,
            self.unit,
            self.time_s,
            self.stage.name(),
            self.segment
        )
    }
}

impl Infeasible {
    /// How far the value is past the limit, in words with its unit and three significant digits
    /// (millimetres for lengths in metres): "0.0213 mm", "1.20 degrees".
    pub fn margin(&self) -> String {
        let (by, unit) = if self.unit == "m" {
            (units::mm_from_m((self.value - self.limit).abs()), "mm")
        } else {
            ((self.value - self.limit).abs(), self.unit)
        };
        format!("{} {unit}", significant(by, 3))
    }
}

/// `x` with `digits` significant digits, in plain notation (at most 12 decimals).
fn significant(x: f64, digits: i32) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let magnitude = x.abs().log10().floor() as i32;
    let decimals = (digits - 1 - magnitude).clamp(0, 12) as usize;
    format!("{x:.decimals$}")
}

struct Breach<'a> {
    segment: &'a Segment,
    time_s: f64,
}

impl Breach<'_> {
    fn err(
        &self,
        constraint: &str,
        subject: String,
        value: f64,
        limit: f64,
        unit: &'static str,
    ) -> PlanError {
        PlanError::Infeasible(Infeasible {
            constraint: constraint.to_string(),
            subject,
            stage: self.segment.stage,
            segment: self.segment.label,
            time_s: self.time_s,
            value,
            limit,
            unit,
        })
    }
}

/// Slack on limits, in each limit's unit, for floating-point round-off at the boundary.
const SLACK: f64 = 1e-9;

/// How a refusal writes a speed and its limit: the speed as computed, the limit as the robot
/// file wrote it (both in the file key's unit).
type InFileUnit = (fn(f64) -> f64, fn(f64) -> f64);
/// m/s written as mm/s.
const IN_MM: InFileUnit = (units::mm_from_m, units::file_mm);
/// rad/s written as degrees/s.
const IN_DEG: InFileUnit = (units::deg_from_rad, units::file_deg);
/// Already in the file's unit.
const AS_IS: InFileUnit = (std::convert::identity, std::convert::identity);

impl Planner {
    /// The base's motion at a planned setpoint, with `vibration_m_s2` added vertically.
    pub fn base_motion(&self, sp: &Setpoint, vibration_m_s2: f64) -> BaseMotion {
        BaseMotion::of_axes(
            sp.acc[CHASSIS] + sp.acc[SLIDE],
            sp.acc[LIFT] + vibration_m_s2,
            sp.pos[SLEW],
            sp.vel[SLEW],
            sp.acc[SLEW],
        )
    }

    /// Amplitude of the transport vibration at a setpoint, m/s²: the robot file's amplitude at
    /// full transport speed, in proportion below it.
    pub fn vibration_amplitude_m_s2(&self, sp: &Setpoint) -> f64 {
        let r = &self.robot;
        let moving = (sp.vel[CHASSIS].abs() / r.chassis.transport_speed_max_m_s).min(1.0);
        r.simulation.transport_vibration_m_s2 * moving
    }

    /// The rod forces, N, a planned setpoint needs with `payload` carried, at the vibration's
    /// extreme that loads the rods most (the largest |F| of any rod).
    pub fn planned_rod_forces_n(
        &self,
        pose: &Pose,
        sp: &Setpoint,
        payload: &Payload,
    ) -> Result<[f64; LEGS], MechanismError> {
        let state = MotionState {
            pose: *pose,
            velocity: pose_velocity(&sp.vel),
            acceleration: pose_velocity(&sp.acc),
        };
        let amplitude = self.vibration_amplitude_m_s2(sp);
        let worst = |f: &[f64; LEGS]| f.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let mut forces = self.mechanism.inverse_dynamics_on(
            &state,
            payload,
            &self.base_motion(sp, amplitude),
        )?;
        if amplitude > 0.0 {
            let other = self.mechanism.inverse_dynamics_on(
                &state,
                payload,
                &self.base_motion(sp, -amplitude),
            )?;
            if worst(&other) > worst(&forces) {
                forces = other;
            }
        }
        Ok(forces)
    }

    /// With a command latency: every rod on its way, stopped from this sample (on at its speed
    /// for the latency, then braking at its rated acceleration), stays within its stroke. The
    /// stop's end is the value reported. Only the rods: a plan never aims at a rod's stroke end,
    /// while the lift and slide are planned to the ends of their travel on purpose (the lift
    /// parks at 0), so there the margin is the axis's own (docs/HARDWARE.md, "Latency").
    fn check_stops(
        &self,
        at: &Breach<'_>,
        rod_lengths_m: &[f64; LEGS],
        rod_speeds_m_s: &[f64; LEGS],
    ) -> Result<(), PlanError> {
        let r = &self.robot;
        let lim = &self.mechanism.params().limits;
        let latency_ms = units::ms_from_s(self.latency.command_s);
        let stop = |p: f64, v: f64, a: f64| p + v.signum() * self.stop_distance_m(v, a);
        for i in 0..LEGS {
            let end = stop(rod_lengths_m[i], rod_speeds_m_s[i], r.rods.accel_max_m_s2);
            let (key, limit) = if end > lim.rod_max_m + SLACK {
                ("rod_max_m", lim.rod_max_m)
            } else if end < lim.rod_min_m - SLACK {
                ("rod_min_m", lim.rod_min_m)
            } else {
                continue;
            };
            return Err(at.err(
                key,
                format!(
                    "rod {} stopping ({latency_ms:.0} ms command latency)",
                    i + 1
                ),
                end,
                limit,
                "m",
            ));
        }
        Ok(())
    }

    /// Checks every sample of a segment against every limit.
    pub(super) fn check(&self, s: &Segment, patient: &Patient) -> Result<(), PlanError> {
        let r = &self.robot;
        let mech = &self.mechanism;
        let lim = &mech.params().limits;
        let step = r.planner.check_step_s;
        let n = (s.duration_s / step).ceil().max(1.0) as usize;
        let dt = s.duration_s / n as f64;
        let payload = if s.carried {
            patient.payload()
        } else {
            Payload::none()
        };
        let mut last_speeds: Option<[f64; 4]> = None;
        for k in 0..=n {
            let tau = (k as f64 * dt).min(s.duration_s);
            let sp = s.sample(tau);
            let at = Breach {
                segment: s,
                time_s: s.t0_s + tau,
            };
            let Some(pose) = pose(&sp.pos) else {
                return Err(at.err(
                    "pose",
                    "spreader pose".into(),
                    units::deg_from_rad(sp.pos[PITCH]),
                    super::super::mechanism::POSE_ANGLE_LIMIT_DEG,
                    "degrees",
                ));
            };
            let analysis = mech.analyse(&pose);
            if let Some(v) = analysis.violations.first() {
                let subject = v
                    .leg()
                    .map_or("the spreader".to_string(), |l| format!("leg {l}"));
                let unit = match v.constraint() {
                    "rod_min_m" | "rod_max_m" => "m",
                    "joint_max_deg" => "degrees",
                    _ => "",
                };
                return Err(at.err(v.constraint(), subject, v.value(), v.limit(), unit));
            }
            let speeds = mech.rod_speeds_m_s(&pose, &pose_velocity(&sp.vel));
            for (i, &v) in speeds.iter().enumerate() {
                if v.abs() > lim.rod_speed_max_m_s + SLACK {
                    return Err(at.err(
                        "rod_speed_max_m_s",
                        format!("rod {}", i + 1),
                        v.abs(),
                        lim.rod_speed_max_m_s,
                        "m/s",
                    ));
                }
                if let Some(prev) = last_speeds {
                    let a = (v - prev[i]) / dt;
                    if a.abs() > r.rods.accel_max_m_s2 + SLACK {
                        return Err(at.err(
                            "rods.accel_max_m_s2",
                            format!("rod {}", i + 1),
                            a.abs(),
                            r.rods.accel_max_m_s2,
                            "m/s²",
                        ));
                    }
                }
            }
            last_speeds = Some(speeds);
            if self.latency.command_s > 0.0 {
                self.check_stops(&at, &analysis.legs.rod_lengths_m, &speeds)?;
            }
            match self.planned_rod_forces_n(&pose, &sp, &payload) {
                Ok(forces) => {
                    if let Some(v) = mech.force_violations(&forces).first() {
                        return Err(at.err(
                            "rod_force_max_n",
                            format!("rod {}", v.leg().unwrap_or(0)),
                            v.value(),
                            v.limit(),
                            "N",
                        ));
                    }
                }
                Err(_) => {
                    return Err(at.err(
                        "condition_max",
                        "the spreader (singular)".into(),
                        analysis.condition_number,
                        lim.condition_max,
                        "",
                    ));
                }
            }
            let travel = [
                (SLIDE, r.slide.travel_m, "slide.travel_mm"),
                (LIFT, r.lift.travel_m, "lift.travel_mm"),
            ];
            for (axis, max, key) in travel {
                if sp.pos[axis] < -SLACK || sp.pos[axis] > max + SLACK {
                    return Err(at.err(
                        key,
                        AXIS_NAMES[axis].into(),
                        units::mm_from_m(sp.pos[axis]),
                        units::file_mm(max),
                        "mm",
                    ));
                }
            }
            if sp.pos[SLEW].abs() > r.slewing.range_rad + SLACK {
                return Err(at.err(
                    "slewing.range_deg",
                    "slewing".into(),
                    units::deg_from_rad(sp.pos[SLEW]),
                    units::file_deg(r.slewing.range_rad),
                    "degrees",
                ));
            }
            let speed_limits = [
                (
                    SLIDE,
                    r.slide.speed_max_m_s,
                    "slide.speed_max_mm_s",
                    IN_MM,
                    "mm/s",
                ),
                (
                    LIFT,
                    r.lift.speed_max_m_s,
                    "lift.speed_max_mm_s",
                    IN_MM,
                    "mm/s",
                ),
                (
                    SLEW,
                    r.slewing.speed_max_rad_s,
                    "slewing.speed_max_deg_s",
                    IN_DEG,
                    "degrees/s",
                ),
                (
                    CHASSIS,
                    self.chassis_speed_max(s.stage),
                    if s.stage == Stage::SteadyTransport {
                        "chassis.transport_speed_max_m_s"
                    } else {
                        "chassis.near_people_speed_max_m_s"
                    },
                    AS_IS,
                    "m/s",
                ),
            ];
            for (axis, max, key, (value_in, limit_in), unit) in speed_limits {
                if sp.vel[axis].abs() > max + SLACK {
                    return Err(at.err(
                        key,
                        AXIS_NAMES[axis].into(),
                        value_in(sp.vel[axis].abs()),
                        limit_in(max),
                        unit,
                    ));
                }
            }
            if s.stage == Stage::SteadyTransport {
                let body_rad = mech.body_angle_rad(sp.pos[PITCH]);
                let c = &r.comfort;
                if body_rad < c.body_angle_min_rad - SLACK {
                    return Err(at.err(
                        "comfort.body_angle_min_deg",
                        "body angle".into(),
                        units::deg_from_rad(body_rad),
                        units::file_deg(c.body_angle_min_rad),
                        "degrees",
                    ));
                }
                if body_rad > c.body_angle_max_rad + SLACK {
                    return Err(at.err(
                        "comfort.body_angle_max_deg",
                        "body angle".into(),
                        units::deg_from_rad(body_rad),
                        units::file_deg(c.body_angle_max_rad),
                        "degrees",
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The carried person's contact state at a setpoint of a segment, noise- and vibration-free.
pub(crate) fn planned_contact(
    planner: &Planner,
    s: &Segment,
    sp: &super::Setpoint,
    patient: &Patient,
) -> Contact {
    let height = planner.platform_height_m(&sp.pos);
    let load = match s.surface {
        Some((_, contact)) => planner.load_fraction(height, contact),
        None => 1.0,
    };
    Contact {
        fitted: true,
        load_fraction: load,
        mass_kg: patient.mass_kg(),
        body_angle_rad: planner.mechanism.body_angle_rad(sp.pos[PITCH]),
        normal_accel_m_s2: sp.acc[LIFT] + sp.acc[Z],
    }
}

/// The largest predicted rate of change of the back pressure along a segment, kPa/s, computed
/// like the comfort statistics' mean rate (loaded taxels, maps [`STATS_INTERVAL_S`] apart).
pub(super) fn predicted_pressure_rate(
    planner: &Planner,
    model: &TactileModel,
    s: &Segment,
    patient: &Patient,
) -> f64 {
    let (rows, cols) = model.size();
    let threshold = planner.robot.comfort.loaded_threshold_kpa as f32;
    let mut prev = PressureMap::zeros(rows, cols);
    let mut cur = PressureMap::zeros(rows, cols);
    let n = (s.duration_s / STATS_INTERVAL_S).ceil().max(1.0) as usize;
    let dt = s.duration_s / n as f64;
    let mut worst = 0.0f64;
    for k in 0..=n {
        let sp = s.sample(k as f64 * dt);
        model.predict(&planned_contact(planner, s, &sp, patient), &mut cur);
        if k > 0 {
            let (mut sum, mut count) = (0.0, 0usize);
            for (a, b) in prev.taxels().iter().zip(cur.taxels()) {
                if *a > threshold || *b > threshold {
                    sum += (b - a).abs() as f64;
                    count += 1;
                }
            }
            if count > 0 {
                worst = worst.max(sum / count as f64 / dt);
            }
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    worst
}

#[cfg(test)]
mod latency_tests {
    //! The command latency of devices on a bus in the plan's check: a stop ahead of every rod.

    use super::super::motion::pose;
    use super::super::{Patient, Plan, Planner, Surface, SurfaceKind, TransferRequest};
    use super::*;
    use crate::config::{MechanismParams, RobotParams};
    use crate::hardware::file::Latency;

    /// The end-to-end tests' bus (tests/tests/fieldbus.rs): a 45 ms cycle.
    const TESTS_CYCLE_MS: f64 = 45.0;
    /// The example hardware file's (config/hardware.example.toml).
    const EXAMPLE_CYCLE_MS: f64 = 10.0;

    fn chair_to_bed(p: &Planner, height_mm: f64, weight_kg: f64) -> Result<Plan, PlanError> {
        let robot = p.robot();
        let request = TransferRequest::new(
            Patient::new(height_mm, weight_kg, robot).unwrap(),
            Surface::new(SurfaceKind::Chair, None, robot, "from").unwrap(),
            Surface::new(SurfaceKind::Bed, None, robot, "to").unwrap(),
            None,
            robot,
        )
        .unwrap();
        p.plan(&request, &p.parked())
    }

    /// The shortest and the longest any rod gets at the check's samples of a plan, m.
    fn rod_extremes_m(p: &Planner, plan: &Plan) -> (f64, f64) {
        let step = p.robot().planner.check_step_s;
        let (mut shortest, mut longest) = (f64::INFINITY, f64::NEG_INFINITY);
        for s in plan
            .approach
            .segments()
            .iter()
            .chain(plan.transfer.segments())
        {
            let n = (s.duration_s / step).ceil().max(1.0) as usize;
            let dt = s.duration_s / n as f64;
            for k in 0..=n {
                let sp = s.sample((k as f64 * dt).min(s.duration_s));
                let pose = pose(&sp.pos).expect("a planned pose");
                let rods = p.mechanism().rod_lengths_m(&pose);
                longest = rods.iter().copied().fold(longest, f64::max);
                shortest = rods.iter().copied().fold(shortest, f64::min);
            }
        }
        (shortest, longest)
    }

    #[test]
    fn the_stop_distance_adds_the_latency_at_speed_to_the_braking() {
        let p = Planner::new(MechanismParams::shipped(), RobotParams::shipped());
        let a = p.robot().rods.accel_max_m_s2;
        let v = MechanismParams::shipped().limits.rod_speed_max_m_s;
        let braking = v * v / (2.0 * a);
        assert!((p.stop_distance_m(v, a) - braking).abs() < 1e-15);
        let bus = p.with_latency(Latency::of_cycle_ms(TESTS_CYCLE_MS));
        // Two cycles (90 ms) at full speed before the brake, then the same braking.
        assert!((bus.stop_distance_m(-v, a) - (v * 0.090 + braking)).abs() < 1e-12);
        assert_eq!(bus.stop_distance_m(0.0, a), 0.0);
    }

    #[test]
    fn a_plan_that_just_fits_the_stroke_is_refused_once_its_commands_are_late() {
        // A rod stroke that ends where the plan's shortest and longest rods are: it fits with
        // the simulated robot's commands, on the tick they are given...
        let shipped = Planner::new(MechanismParams::shipped(), RobotParams::shipped());
        let plan = chair_to_bed(&shipped, 1700.0, 72.0).expect("the shipped plan");
        let (shortest, longest) = rod_extremes_m(&shipped, &plan);
        let mut mechanism = MechanismParams::shipped();
        mechanism.limits.rod_min_m = shortest - 1e-7;
        mechanism.limits.rod_max_m = longest + 1e-7;
        let tight = Planner::new(mechanism, RobotParams::shipped());
        assert!(tight.latency() == Latency::NONE);
        chair_to_bed(&tight, 1700.0, 72.0).expect("fits with no latency");
        // ...but a rod still moving toward that end goes past it when its stop arrives two bus
        // cycles late: refused, naming the stroke, the rod and the latency.
        let late = tight.with_latency(Latency::of_cycle_ms(TESTS_CYCLE_MS));
        match chair_to_bed(&late, 1700.0, 72.0) {
            Err(PlanError::Infeasible(i)) => {
                assert!(
                    (i.constraint == "rod_max_m" && i.value > i.limit)
                        || (i.constraint == "rod_min_m" && i.value < i.limit),
                    "{i}"
                );
                assert!(
                    i.subject.contains("stopping (90 ms command latency)"),
                    "{i}"
                );
            }
            other => panic!("not refused: {:?}", other.map(|_| ())),
        }
    }

    #[test]
    fn the_shipped_transfers_leave_room_to_stop_on_the_tests_bus_and_the_examples() {
        for cycle_ms in [EXAMPLE_CYCLE_MS, TESTS_CYCLE_MS] {
            let p = Planner::new(MechanismParams::shipped(), RobotParams::shipped())
                .with_latency(Latency::of_cycle_ms(cycle_ms));
            for (h, w) in super::super::PAPER_SUBJECTS {
                chair_to_bed(&p, h, w)
                    .unwrap_or_else(|e| panic!("{h} mm {w} kg at a {cycle_ms} ms cycle: {e}"));
            }
        }
    }
}
