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
            ((self.value - self.limit).abs() * 1000.0, "mm")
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

    /// Checks every sample of a segment against every limit.
    pub(super) fn check(&self, s: &Segment, patient: &Patient) -> Result<(), PlanError> {
        let r = &self.robot;
        let mech = &self.mechanism;
        let lim = &mech.params().limits;
        let step = r.planner.check_step_ms / 1000.0;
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
                    sp.pos[PITCH].to_degrees(),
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
                (SLIDE, r.slide.travel_mm / 1000.0, "slide.travel_mm"),
                (LIFT, r.lift.travel_mm / 1000.0, "lift.travel_mm"),
            ];
            for (axis, max, key) in travel {
                if sp.pos[axis] < -SLACK || sp.pos[axis] > max + SLACK {
                    return Err(at.err(
                        key,
                        AXIS_NAMES[axis].into(),
                        sp.pos[axis] * 1000.0,
                        max * 1000.0,
                        "mm",
                    ));
                }
            }
            if sp.pos[SLEW].abs() > r.slewing.range_deg.to_radians() + SLACK {
                return Err(at.err(
                    "slewing.range_deg",
                    "slewing".into(),
                    sp.pos[SLEW].to_degrees(),
                    r.slewing.range_deg,
                    "degrees",
                ));
            }
            let speed_limits = [
                (
                    SLIDE,
                    r.slide.speed_max_mm_s / 1000.0,
                    "slide.speed_max_mm_s",
                    1000.0,
                    "mm/s",
                ),
                (
                    LIFT,
                    r.lift.speed_max_mm_s / 1000.0,
                    "lift.speed_max_mm_s",
                    1000.0,
                    "mm/s",
                ),
                (
                    SLEW,
                    r.slewing.speed_max_deg_s.to_radians(),
                    "slewing.speed_max_deg_s",
                    180.0 / std::f64::consts::PI,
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
                    1.0,
                    "m/s",
                ),
            ];
            for (axis, max, key, scale, unit) in speed_limits {
                if sp.vel[axis].abs() > max + SLACK {
                    return Err(at.err(
                        key,
                        AXIS_NAMES[axis].into(),
                        sp.vel[axis].abs() * scale,
                        max * scale,
                        unit,
                    ));
                }
            }
            if s.stage == Stage::SteadyTransport {
                let body = mech.body_angle_rad(sp.pos[PITCH]).to_degrees();
                let c = &r.comfort;
                if body < c.body_angle_min_deg - SLACK {
                    return Err(at.err(
                        "comfort.body_angle_min_deg",
                        "body angle".into(),
                        body,
                        c.body_angle_min_deg,
                        "degrees",
                    ));
                }
                if body > c.body_angle_max_deg + SLACK {
                    return Err(at.err(
                        "comfort.body_angle_max_deg",
                        "body angle".into(),
                        body,
                        c.body_angle_max_deg,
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
        body_angle_deg: planner.mechanism.body_angle_rad(sp.pos[PITCH]).to_degrees(),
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
