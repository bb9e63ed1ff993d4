//! Planned motion: segments that move every axis along a minimum-jerk quintic, and the sampling of
//! a motion at a time.

use super::{AXES, Axes, PITCH, Stage, X, YAW, Z};
use crate::mechanism::Pose;
use crate::tactile::SurveyStage;
use nalgebra::Vector4;

/// Peak of s'(τ) for s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ (at τ = ½).
pub const QUINTIC_PEAK_SPEED: f64 = 1.875;
/// Peak of |s''(τ)| (at τ = ½ ∓ √3/6).
pub const QUINTIC_PEAK_ACCEL: f64 = 5.773_502_691_896_258;

/// Where every axis should be at an instant, with its velocity and acceleration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Positions.
    pub pos: Axes,
    /// Velocities.
    pub vel: Axes,
    /// Accelerations.
    pub acc: Axes,
}

impl Setpoint {
    /// Standing still at a position.
    pub fn at_rest(pos: Axes) -> Self {
        Self {
            pos,
            vel: [0.0; AXES],
            acc: [0.0; AXES],
        }
    }
}

/// One smooth move of every axis from `from` to `to`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// The transfer stage it belongs to.
    pub stage: Stage,
    /// The survey stage it counts toward, if the person is carried.
    pub survey: Option<SurveyStage>,
    /// What it does, in words.
    pub label: &'static str,
    /// Start positions.
    pub from: Axes,
    /// End positions.
    pub to: Axes,
    /// Start time within its motion, s.
    pub t0_s: f64,
    /// Duration, s.
    pub duration_s: f64,
    /// Whether the person is in the sling (forces are checked with their weight).
    pub carried: bool,
    /// The surface under the sling (position along the line, contact height), if the load
    /// depends on the platform's height over it.
    pub surface: Option<(f64, f64)>,
    /// How much the comfort governor stretched it (1 when it did not).
    pub governor_stretch: f64,
}

impl Segment {
    /// The setpoint `t_s` into the segment (clamped to it).
    pub fn sample(&self, t_s: f64) -> Setpoint {
        let t = self.duration_s;
        let tau = (t_s / t).clamp(0.0, 1.0);
        let (t2, t3) = (tau * tau, tau * tau * tau);
        let s = t3 * (10.0 - 15.0 * tau + 6.0 * t2);
        let ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2) / t;
        let dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2) / (t * t);
        let mut sp = Setpoint::at_rest(self.from);
        for i in 0..AXES {
            let d = self.to[i] - self.from[i];
            sp.pos[i] = self.from[i] + d * s;
            sp.vel[i] = d * ds;
            sp.acc[i] = d * dds;
        }
        sp
    }
}

/// A sequence of segments, back to back.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    segments: Vec<Segment>,
}

impl Motion {
    /// A motion from segments whose `t0_s` follow each other. Only the planner (and the
    /// executor's reversal of a planned path) builds motions, so every motion is a checked one.
    pub(crate) fn new(segments: Vec<Segment>) -> Self {
        Self { segments }
    }

    /// The segments.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        self.segments.last().map_or(0.0, |s| s.t0_s + s.duration_s)
    }

    /// Where the motion ends (None when it has no segment).
    pub fn end(&self) -> Option<Axes> {
        self.segments.last().map(|s| s.to)
    }

    /// The segment index covering `t_s`, searching forward from `hint` (the executor's cursor).
    pub fn segment_at(&self, t_s: f64, hint: usize) -> Option<usize> {
        if self.segments.is_empty() {
            return None;
        }
        let mut i = hint.min(self.segments.len() - 1);
        while i > 0 && t_s < self.segments[i].t0_s {
            i -= 1;
        }
        while i + 1 < self.segments.len()
            && t_s >= self.segments[i].t0_s + self.segments[i].duration_s
        {
            i += 1;
        }
        Some(i)
    }
}

/// The spreader pose of a set of axes (None if it is not a valid pose).
pub fn pose(a: &Axes) -> Option<Pose> {
    Pose::new(a[X], a[Z], a[PITCH], a[YAW]).ok()
}

/// The spreader's q̇ from the axes' velocities.
pub fn pose_velocity(v: &Axes) -> Vector4<f64> {
    Vector4::new(v[X], v[Z], v[PITCH], v[YAW])
}
