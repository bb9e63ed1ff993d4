//! The real clock the control loop keeps its deadlines against: the OS monotonic clock, sleeping
//! until shortly before each deadline and busy-waiting the rest (`control.spin_us`), because a
//! plain sleep wakes tens to hundreds of microseconds late. robot-core reads no clock; this is the
//! binary's.

use robot_core::control::Clock;
use std::time::{Duration, Instant};

/// The monotonic clock with a final busy-wait.
#[derive(Debug, Clone)]
pub struct MonotonicClock {
    origin: Instant,
    spin: Duration,
}

impl MonotonicClock {
    /// A clock from now, busy-waiting the last `spin_us` microseconds before each deadline.
    pub fn new(spin_us: f64) -> Self {
        Self {
            origin: Instant::now(),
            spin: Duration::from_nanos((spin_us * 1000.0).max(0.0) as u64),
        }
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&mut self) -> u64 {
        self.origin.elapsed().as_nanos() as u64
    }

    fn sleep_until_ns(&mut self, deadline_ns: u64) {
        loop {
            let now = self.now_ns();
            if now >= deadline_ns {
                return;
            }
            let left = Duration::from_nanos(deadline_ns - now);
            if left > self.spin {
                std::thread::sleep(left - self.spin);
            } else {
                std::hint::spin_loop();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn it_never_wakes_before_the_deadline() {
        let mut c = MonotonicClock::new(100.0);
        for k in 1..=20u64 {
            let deadline = c.now_ns() + k * 100_000;
            c.sleep_until_ns(deadline);
            assert!(c.now_ns() >= deadline);
        }
    }
}
