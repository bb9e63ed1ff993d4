//! The spreader rods' duty-cycle budget. Electric push rods are rated for intermittent duty (the
//! robot file's `[duty]`: the LA36's 20% at full load; the care-bed rule of 2 min on, 18 min
//! off). Each rod's on-time fills a budget of `duty.on_time_max_s`; rest drains it at
//! `on_time_max_s / off_time_s` per second, so a full budget is clear after `off_time_s` and a
//! rod worked without pause settles at the rated on/off ratio. A transfer whose planned on-time
//! would overfill a rod's budget is refused, naming the rod and how long to wait.
//!
//! Pure: time is an argument; no allocation after construction (the loop advances it every tick).

use crate::config::Duty;
use crate::mechanism::LEGS;

/// Why a motion would exceed a rod's duty budget.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error(
    "rod {rod} needs {needed_s:.0} s of on-time but has {left_s:.0} s of its duty budget left (duty.on_time_max_s = {max_s:.0} s); wait {wait_s:.0} s ({wait_min:.1} min) for it to cool",
    wait_min = wait_s / 60.0
)]
pub struct DutyExceeded {
    /// The rod, 1–4.
    pub rod: usize,
    /// On-time the motion needs, s.
    pub needed_s: f64,
    /// On-time left in the rod's budget now, s.
    pub left_s: f64,
    /// The budget, s.
    pub max_s: f64,
    /// Rest after which the motion fits, s.
    pub wait_s: f64,
}

/// Each rod's used on-time against its rating.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DutyBudget {
    max_s: f64,
    drain_per_s: f64,
    on_speed_m_s: f64,
    used_s: [f64; LEGS],
}

impl DutyBudget {
    /// A budget for the robot file's rating, every rod rested.
    pub fn new(duty: &Duty) -> Self {
        Self {
            max_s: duty.on_time_max_s,
            drain_per_s: duty.on_time_max_s / duty.off_time_s,
            on_speed_m_s: duty.on_speed_m_s,
            used_s: [0.0; LEGS],
        }
    }

    /// The same rating with each rod's used on-time set (restored after a restart), clamped to
    /// what the budget can hold; a value that is not a finite number counts as a full budget.
    pub fn with_used(self, used_s: [f64; LEGS]) -> Self {
        Self {
            used_s: used_s.map(|u| {
                if u.is_finite() {
                    u.clamp(0.0, self.max_s)
                } else {
                    self.max_s
                }
            }),
            ..self
        }
    }

    /// Used on-time of each rod, s.
    pub fn used_s(&self) -> [f64; LEGS] {
        self.used_s
    }

    /// On-time left of each rod's budget, s.
    pub fn left_s(&self) -> [f64; LEGS] {
        self.used_s.map(|u| (self.max_s - u).max(0.0))
    }

    /// The budget, s.
    pub fn max_s(&self) -> f64 {
        self.max_s
    }

    /// Whether a rod commanded at this speed counts as on.
    pub fn is_on(&self, speed_m_s: f64) -> bool {
        speed_m_s.abs() > self.on_speed_m_s
    }

    /// Moves on by `dt_s` with the rods commanded at these speeds: a rod that is on uses its
    /// budget, one that is off recovers.
    pub fn advance(&mut self, dt_s: f64, speeds_m_s: &[f64; LEGS]) {
        for (used, speed) in self.used_s.iter_mut().zip(speeds_m_s) {
            if speed.abs() > self.on_speed_m_s {
                *used += dt_s;
            } else {
                *used = (*used - self.drain_per_s * dt_s).max(0.0);
            }
        }
    }

    /// Every rod rested for `elapsed_s` (e.g. while the server was stopped).
    pub fn rest(&mut self, elapsed_s: f64) {
        if elapsed_s > 0.0 {
            self.advance(elapsed_s, &[0.0; LEGS]);
        }
    }

    /// Whether a motion needing `needed_s` of on-time per rod fits now; the first rod that does
    /// not, with the rest that would make it fit. Rest during the motion is not counted.
    pub fn check(&self, needed_s: &[f64; LEGS]) -> Result<(), DutyExceeded> {
        for (i, (&used, &needed)) in self.used_s.iter().zip(needed_s).enumerate() {
            let over = used + needed - self.max_s;
            if over > 0.0 {
                return Err(DutyExceeded {
                    rod: i + 1,
                    needed_s: needed,
                    left_s: (self.max_s - used).max(0.0),
                    max_s: self.max_s,
                    wait_s: if needed > self.max_s {
                        f64::INFINITY
                    } else {
                        over / self.drain_per_s
                    },
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RobotParams;

    fn budget() -> DutyBudget {
        DutyBudget::new(&RobotParams::shipped().duty)
    }

    #[test]
    fn work_uses_the_budget_and_rest_gives_it_back_at_the_rated_ratio() {
        let d = RobotParams::shipped().duty;
        let mut b = budget();
        b.advance(30.0, &[0.005, 0.0, -0.005, 0.0001]);
        assert_eq!(b.used_s(), [30.0, 0.0, 30.0, 0.0]);
        // A full budget is clear after the rated rest.
        let mut full = budget().with_used([d.on_time_max_s; LEGS]);
        full.rest(d.off_time_s);
        assert!(full.used_s().iter().all(|u| u.abs() < 1e-9), "{full:?}");
        // Worked at the rated on/off ratio, a rod neither gains nor loses budget.
        let mut cycling = budget().with_used([60.0; LEGS]);
        for _ in 0..10 {
            cycling.advance(d.on_time_max_s, &[0.005; LEGS]);
            cycling.rest(d.off_time_s);
        }
        assert!((cycling.used_s()[0] - 60.0).abs() < 1e-6, "{cycling:?}");
    }

    #[test]
    fn a_motion_beyond_the_budget_is_refused_naming_the_rod_and_the_wait() {
        let d = RobotParams::shipped().duty;
        let b = budget().with_used([10.0, 100.0, 0.0, 0.0]);
        assert!(b.check(&[50.0, 20.0, 50.0, 50.0]).is_ok());
        let e = b.check(&[50.0, 30.0, 50.0, 50.0]).unwrap_err();
        assert_eq!(e.rod, 2);
        assert!((e.left_s - 20.0).abs() < 1e-9);
        // 10 s over the budget drains in 10 s × off/on.
        assert!((e.wait_s - 10.0 * d.off_time_s / d.on_time_max_s).abs() < 1e-9);
        let text = e.to_string();
        assert!(
            text.contains("rod 2") && text.contains("wait 90 s"),
            "{text}"
        );
        // Resting that long makes it fit.
        let mut rested = b;
        rested.rest(e.wait_s + 1e-6);
        assert!(rested.check(&[50.0, 30.0, 50.0, 50.0]).is_ok());
    }

    #[test]
    fn a_restored_budget_is_clamped_and_garbage_counts_as_full() {
        let b = budget().with_used([-5.0, 1e9, f64::NAN, 12.5]);
        assert_eq!(b.used_s(), [0.0, b.max_s(), b.max_s(), 12.5]);
    }
}
