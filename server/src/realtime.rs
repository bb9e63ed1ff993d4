//! The real clock the control loop keeps its deadlines against: the OS monotonic clock, sleeping
//! until shortly before each deadline and busy-waiting the rest (`control.spin_us`), because a
//! plain sleep wakes tens to hundreds of microseconds late. robot-core reads no clock; this is the
//! binary's.

use robot_core::control::Clock;
use std::time::Duration;

/// Puts the calling thread under SCHED_FIFO at `priority` (1–99), so the control loop preempts
/// every ordinary thread (the API's workers, the recorders, a compiler): without it a busy machine
/// delays ticks by milliseconds. Needs root or `CAP_SYS_NICE`; 0 leaves the thread as it is.
pub fn make_current_thread_realtime(priority: u8) -> Result<(), String> {
    if priority == 0 {
        return Ok(());
    }
    use thread_priority::{
        RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
        set_thread_priority_and_policy, thread_native_id,
    };
    let value = ThreadPriorityValue::try_from(priority).map_err(|e| e.to_string())?;
    set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    )
    .map_err(|e| format!("{e:?}"))
}

/// The monotonic clock with a final busy-wait.
#[derive(Debug, Clone)]
pub struct MonotonicClock {
    /// CLOCK_MONOTONIC at the clock's 0, ns.
    origin_ns: u64,
    /// The last reading, ns since the origin (what a failed read gives: never backwards).
    last_ns: u64,
    spin: Duration,
}

/// CLOCK_MONOTONIC, ns (what `Instant` reads on Linux), or `None` if it cannot be read.
fn monotonic_ns() -> Option<u64> {
    let t = nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).ok()?;
    Some(t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64)
}

impl MonotonicClock {
    /// A clock from now, busy-waiting the last `spin_us` microseconds before each deadline.
    pub fn new(spin_us: f64) -> Self {
        Self {
            origin_ns: monotonic_ns().unwrap_or(0),
            last_ns: 0,
            spin: Duration::from_nanos((spin_us * 1000.0).max(0.0) as u64),
        }
    }

    /// Where `at_ns` of this clock is on CLOCK_MONOTONIC, ns: the same clock, from its origin.
    pub fn monotonic_ns_at(&self, at_ns: u64) -> u64 {
        self.origin_ns + at_ns
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&mut self) -> u64 {
        if let Some(now) = monotonic_ns() {
            self.last_ns = self.last_ns.max(now.saturating_sub(self.origin_ns));
        }
        self.last_ns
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

/// The simulated-time factor the control loop runs at, shared with the API: 1 is real time, 0
/// as fast as possible.
#[derive(Debug)]
pub struct SpeedSetting(std::sync::atomic::AtomicU64);

impl SpeedSetting {
    /// A setting at this factor.
    pub fn new(factor: f64) -> Self {
        Self(std::sync::atomic::AtomicU64::new(factor.to_bits()))
    }
    /// The factor.
    pub fn get(&self) -> f64 {
        f64::from_bits(self.0.load(std::sync::atomic::Ordering::Relaxed))
    }
    /// Sets the factor.
    pub fn set(&self, factor: f64) {
        self.0
            .store(factor.to_bits(), std::sync::atomic::Ordering::Relaxed);
    }
}

/// Robot time that runs at a factor of real time, or as fast as the loop goes, changeable while
/// the loop runs. At a factor it waits like [`MonotonicClock`] (sleep, then spin the last
/// `spin_us` of real time); as fast as possible it jumps to each deadline.
#[derive(Debug)]
pub struct ScaledClock {
    real: MonotonicClock,
    speed: std::sync::Arc<SpeedSetting>,
    factor: f64,
    anchor_real_ns: u64,
    anchor_robot_ns: u64,
    robot_now_ns: u64,
}

impl ScaledClock {
    /// A clock starting at robot time 0.
    pub fn new(spin_us: f64, speed: std::sync::Arc<SpeedSetting>) -> Self {
        let mut real = MonotonicClock::new(spin_us);
        let factor = speed.get();
        let anchor_real_ns = real.now_ns();
        Self {
            real,
            speed,
            factor,
            anchor_real_ns,
            anchor_robot_ns: 0,
            robot_now_ns: 0,
        }
    }

    /// Where robot time `robot_ns` is (or was) on CLOCK_MONOTONIC, ns, at the factor since the
    /// last change of it; `None` when robot time does not follow real time (as fast as
    /// possible). The loop's robot time 0 is logged with it when devices are on a bus.
    pub fn monotonic_ns_at(&self, robot_ns: u64) -> Option<u64> {
        if self.factor <= 0.0 {
            return None;
        }
        if self.factor == 1.0 && robot_ns >= self.anchor_robot_ns {
            // Real time: exact, in whole nanoseconds.
            let real_ns = self.anchor_real_ns + (robot_ns - self.anchor_robot_ns);
            return Some(self.real.monotonic_ns_at(real_ns));
        }
        let since = robot_ns as f64 - self.anchor_robot_ns as f64;
        let real_ns = self.anchor_real_ns as f64 + since / self.factor;
        (real_ns >= 0.0).then(|| self.real.monotonic_ns_at(real_ns.round() as u64))
    }

    fn robot_at(&self, real_ns: u64) -> u64 {
        if self.factor > 0.0 {
            self.anchor_robot_ns
                + ((real_ns.saturating_sub(self.anchor_real_ns)) as f64 * self.factor) as u64
        } else {
            self.robot_now_ns
        }
    }

    /// Picks up a changed factor, continuing robot time from where it is.
    fn sync(&mut self) {
        let wanted = self.speed.get();
        if wanted != self.factor {
            let real = self.real.now_ns();
            let now = self.robot_at(real).max(self.robot_now_ns);
            self.factor = wanted;
            self.anchor_real_ns = real;
            self.anchor_robot_ns = now;
            self.robot_now_ns = now;
        }
    }
}

impl Clock for ScaledClock {
    fn now_ns(&mut self) -> u64 {
        self.sync();
        let real = self.real.now_ns();
        self.robot_now_ns = self.robot_at(real).max(self.robot_now_ns);
        self.robot_now_ns
    }

    fn sleep_until_ns(&mut self, deadline_ns: u64) {
        self.sync();
        if self.factor <= 0.0 {
            self.robot_now_ns = self.robot_now_ns.max(deadline_ns);
            return;
        }
        let real_deadline = self.anchor_real_ns
            + ((deadline_ns.saturating_sub(self.anchor_robot_ns)) as f64 / self.factor) as u64;
        self.real.sleep_until_ns(real_deadline);
    }
}
