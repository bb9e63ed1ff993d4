//! Executes a planned motion tick by tick, with a clock of its own that can be slowed to a stop
//! and brought back (pause and resume ramp it; a hold freezes it at once).

use crate::plan::{AXES, Axes, Motion, Segment, Setpoint};
use crate::tactile::SurveyStage;

/// A carried segment played back lowers the person: it counts toward the lowering stage.
fn lowering(survey: Option<SurveyStage>) -> Option<SurveyStage> {
    survey.map(|_| SurveyStage::Lowering)
}

/// What a motion is for: decides the phase it runs in and where it ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionKind {
    /// Drive up and reach under the person.
    Approach,
    /// Lift, carry and lower.
    Transfer,
    /// An aborted lift played back to the source.
    ReturnToSource,
    /// Lowering onto a surface after an abort in transport.
    Lowering,
    /// A slow recovery lowering after a hold.
    Recovery,
}

/// A motion under way.
#[derive(Debug, Clone)]
pub struct Executor {
    motion: Motion,
    kind: MotionKind,
    t_s: f64,
    rate: f64,
    target_rate: f64,
    ramp_per_s: f64,
    cursor: usize,
}

impl Executor {
    /// Starts a motion at full rate; `ramp_s` is the pause and resume ramp time.
    pub fn new(motion: Motion, kind: MotionKind, ramp_s: f64) -> Self {
        Self {
            motion,
            kind,
            t_s: 0.0,
            rate: 1.0,
            target_rate: 1.0,
            ramp_per_s: if ramp_s > 0.0 {
                1.0 / ramp_s
            } else {
                f64::INFINITY
            },
            cursor: 0,
        }
    }

    /// What the motion is for.
    pub fn kind(&self) -> MotionKind {
        self.kind
    }

    /// Share of the motion done, 0–1.
    pub fn progress(&self) -> f64 {
        let d = self.motion.duration_s();
        if d > 0.0 {
            (self.t_s / d).clamp(0.0, 1.0)
        } else {
            1.0
        }
    }

    /// Whether the motion has run to its end.
    pub fn done(&self) -> bool {
        self.t_s >= self.motion.duration_s()
    }

    /// Whether its clock is stopped.
    pub fn stopped(&self) -> bool {
        self.rate == 0.0
    }

    /// Whether it is running or about to (not stopped and not ramping down).
    pub fn running(&self) -> bool {
        self.target_rate > 0.0 && !self.done()
    }

    /// Ramp the clock down to a stop.
    pub fn pause(&mut self) {
        self.target_rate = 0.0;
    }

    /// Ramp the clock back up.
    pub fn resume(&mut self) {
        self.target_rate = 1.0;
    }

    /// Stop the clock at once.
    pub fn freeze(&mut self) {
        self.rate = 0.0;
        self.target_rate = 0.0;
    }

    /// The segment under way.
    pub fn segment(&self) -> Option<&Segment> {
        self.motion.segments().get(self.cursor)
    }

    /// Advances by `dt_s` and returns the setpoint. Velocities scale with the clock's rate and
    /// accelerations pick up its change, so a ramp is a smooth slow-down along the same path.
    pub fn step(&mut self, dt_s: f64) -> Setpoint {
        let before = self.rate;
        let change = self.ramp_per_s * dt_s;
        self.rate = if self.target_rate > self.rate {
            (self.rate + change).min(self.target_rate)
        } else {
            (self.rate - change).max(self.target_rate)
        };
        let rate_dot = (self.rate - before) / dt_s;
        self.t_s = (self.t_s + self.rate * dt_s).min(self.motion.duration_s());
        self.setpoint(rate_dot)
    }

    /// The setpoint at the current time without advancing (at rest if the clock is stopped).
    pub fn hold_point(&self) -> Setpoint {
        self.setpoint(0.0)
    }

    fn setpoint(&self, rate_dot: f64) -> Setpoint {
        let Some(segment) = self
            .motion
            .segment_at(self.t_s, self.cursor)
            .and_then(|i| self.motion.segments().get(i))
        else {
            return Setpoint::at_rest([0.0; AXES]);
        };
        let mut sp = segment.sample(self.t_s - segment.t0_s);
        for i in 0..AXES {
            sp.acc[i] = sp.acc[i] * self.rate * self.rate + sp.vel[i] * rate_dot;
            sp.vel[i] *= self.rate;
        }
        sp
    }

    /// Moves the cursor to the segment under way; returns whether it changed.
    pub fn advance_cursor(&mut self) -> bool {
        let next = self.motion.segment_at(self.t_s, self.cursor).unwrap_or(0);
        let changed = next != self.cursor;
        self.cursor = next;
        changed
    }

    /// The motion back along the path already travelled, from where the clock stopped to the
    /// motion's start: the current segment's part, then the earlier segments reversed. Each leg is
    /// a straight line in axis space, so its reverse is the same checked path; a partial leg that
    /// covers a share f of its segment takes √f of its time, which keeps its peak speed and
    /// acceleration within the original's.
    pub fn reversed(&self) -> Option<Motion> {
        let segments = self.motion.segments();
        let here = self.motion.segment_at(self.t_s, self.cursor)?;
        let current = segments[here];
        let tau = self.t_s - current.t0_s;
        let fraction = (tau / current.duration_s).clamp(0.0, 1.0);
        let mut out = Vec::with_capacity(here + 1);
        let mut t0 = 0.0;
        let position: Axes = current.sample(tau).pos;
        if fraction > 0.0 {
            let duration_s = current.duration_s * fraction.sqrt();
            out.push(Segment {
                from: position,
                to: current.from,
                t0_s: t0,
                duration_s,
                label: "return along the path",
                survey: lowering(current.survey),
                ..current
            });
            t0 += duration_s;
        }
        for s in segments[..here].iter().rev() {
            out.push(Segment {
                from: s.to,
                to: s.from,
                t0_s: t0,
                label: "return along the path",
                survey: lowering(s.survey),
                ..*s
            });
            t0 += s.duration_s;
        }
        (!out.is_empty()).then(|| Motion::new(out))
    }
}
