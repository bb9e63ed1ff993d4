//! The loop's latest state, published every tick for any number of readers without a lock: a
//! sequence lock over atomic words. The writer (the loop) never waits; a reader retries the rare
//! read that overlapped a write.

use super::{FaultCode, Phase};
use crate::mechanism::LEGS;
use crate::plan::{RobotAxes, Stage};
use std::sync::atomic::{AtomicU64, Ordering, fence};

/// The state any reader can take.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Snapshot {
    /// Tick number.
    pub tick: u64,
    /// Time, s.
    pub t_s: f64,
    /// Phase (see [`Phase::from_code`]).
    pub phase: u8,
    /// Transfer stage index + 1 (0 = none).
    pub stage: u8,
    /// Share of the current motion done, 0–1.
    pub progress: f64,
    /// Measured rod lengths, m.
    pub rod_lengths_m: [f64; LEGS],
    /// Measured rod forces, N.
    pub rod_forces_n: [f64; LEGS],
    /// Measured chassis, slewing, slide and lift positions.
    pub axes: RobotAxes,
    /// Body angle, rad.
    pub body_angle_rad: f64,
    /// Latest fault (see [`FaultCode::from_number`]; 0 = none).
    pub fault: u8,
    /// Its rod (0 = none).
    pub fault_rod: u8,
    /// When it was detected, s.
    pub fault_t_s: f64,
    /// Highest taxel, kPa.
    pub pressure_peak_kpa: f64,
    /// Mean taxel, kPa.
    pub pressure_mean_kpa: f64,
    /// A person is (or may be) in the sling.
    pub person_in_sling: bool,
    /// Motion needs a live heartbeat.
    pub heartbeat_required: bool,
    /// The emergency-stop input is pressed.
    pub estop_input: bool,
    /// Each rod's used duty-cycle on-time, s (of `duty.on_time_max_s`).
    pub duty_used_s: [f64; LEGS],
    /// The mass the rods measured in the sling at the transfer's load check, kg (NaN before it).
    pub measured_load_kg: f64,
}

impl Snapshot {
    /// The phase.
    pub fn phase(&self) -> Phase {
        Phase::from_code(self.phase)
    }
    /// The transfer stage.
    pub fn stage(&self) -> Option<Stage> {
        self.stage
            .checked_sub(1)
            .and_then(|i| Stage::ALL.get(i as usize).copied())
    }
    /// The latest fault.
    pub fn fault(&self) -> Option<FaultCode> {
        FaultCode::from_number(self.fault)
    }

    fn to_words(self) -> [u64; WORDS] {
        let mut w = [0u64; WORDS];
        w[0] = self.tick;
        w[1] = self.t_s.to_bits();
        w[2] = u64::from(self.phase)
            | u64::from(self.stage) << 8
            | u64::from(self.fault) << 16
            | u64::from(self.fault_rod) << 24
            | u64::from(self.person_in_sling) << 32
            | u64::from(self.heartbeat_required) << 33
            | u64::from(self.estop_input) << 34;
        w[3] = self.progress.to_bits();
        let axes = self.axes.to_array();
        for i in 0..LEGS {
            w[4 + i] = self.rod_lengths_m[i].to_bits();
            w[8 + i] = self.rod_forces_n[i].to_bits();
            w[12 + i] = axes[i].to_bits();
        }
        w[16] = self.body_angle_rad.to_bits();
        w[17] = self.fault_t_s.to_bits();
        w[18] = self.pressure_peak_kpa.to_bits();
        w[19] = self.pressure_mean_kpa.to_bits();
        for i in 0..LEGS {
            w[20 + i] = self.duty_used_s[i].to_bits();
        }
        w[24] = self.measured_load_kg.to_bits();
        w
    }

    fn from_words(w: &[u64; WORDS]) -> Self {
        let f = f64::from_bits;
        Self {
            tick: w[0],
            t_s: f(w[1]),
            phase: w[2] as u8,
            stage: (w[2] >> 8) as u8,
            fault: (w[2] >> 16) as u8,
            fault_rod: (w[2] >> 24) as u8,
            person_in_sling: (w[2] >> 32) & 1 == 1,
            heartbeat_required: (w[2] >> 33) & 1 == 1,
            estop_input: (w[2] >> 34) & 1 == 1,
            progress: f(w[3]),
            rod_lengths_m: std::array::from_fn(|i| f(w[4 + i])),
            rod_forces_n: std::array::from_fn(|i| f(w[8 + i])),
            axes: RobotAxes::from_array(std::array::from_fn(|i| f(w[12 + i]))),
            body_angle_rad: f(w[16]),
            fault_t_s: f(w[17]),
            pressure_peak_kpa: f(w[18]),
            pressure_mean_kpa: f(w[19]),
            duty_used_s: std::array::from_fn(|i| f(w[20 + i])),
            measured_load_kg: f(w[24]),
        }
    }
}

const WORDS: usize = 25;

/// A single-writer, many-reader cell holding the latest [`Snapshot`].
#[derive(Debug, Default)]
pub struct SnapshotCell {
    seq: AtomicU64,
    words: [AtomicU64; WORDS],
}

impl SnapshotCell {
    /// Publishes a snapshot. Only the loop calls this (one writer).
    pub fn publish(&self, s: &Snapshot) {
        let seq = self.seq.load(Ordering::Relaxed);
        self.seq.store(seq.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        for (cell, w) in self.words.iter().zip(s.to_words()) {
            cell.store(w, Ordering::Relaxed);
        }
        self.seq.store(seq.wrapping_add(2), Ordering::Release);
    }

    /// The latest snapshot.
    pub fn read(&self) -> Snapshot {
        loop {
            let before = self.seq.load(Ordering::Acquire);
            if before % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let words: [u64; WORDS] =
                std::array::from_fn(|i| self.words[i].load(Ordering::Relaxed));
            fence(Ordering::Acquire);
            if self.seq.load(Ordering::Relaxed) == before {
                return Snapshot::from_words(&words);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn a_snapshot_round_trips() {
        let s = Snapshot {
            tick: 42,
            t_s: 0.042,
            phase: Phase::Lift.code(),
            stage: 2,
            progress: 0.5,
            rod_lengths_m: [0.4, 0.5, 0.45, 0.5],
            rod_forces_n: [100.0, -20.0, 300.0, -20.0],
            axes: RobotAxes::from_array([1.0, 0.0, 0.38, 0.1]),
            body_angle_rad: 0.22,
            fault: FaultCode::Overload.number(),
            fault_rod: 3,
            fault_t_s: 0.04,
            pressure_peak_kpa: 20.0,
            pressure_mean_kpa: 9.0,
            person_in_sling: true,
            heartbeat_required: true,
            estop_input: false,
            duty_used_s: [1.5, 0.0, 119.0, 2.25],
            measured_load_kg: 71.5,
        };
        let cell = SnapshotCell::default();
        cell.publish(&s);
        assert_eq!(cell.read(), s);
        assert_eq!(cell.read().phase(), Phase::Lift);
        assert_eq!(cell.read().stage(), Some(Stage::Lift));
        assert_eq!(cell.read().fault(), Some(FaultCode::Overload));
    }

    #[test]
    fn readers_never_see_a_torn_snapshot() {
        let cell = Arc::new(SnapshotCell::default());
        let writer = {
            let cell = cell.clone();
            std::thread::spawn(move || {
                for k in 0..200_000u64 {
                    let v = k as f64;
                    cell.publish(&Snapshot {
                        tick: k,
                        t_s: v,
                        rod_lengths_m: [v; LEGS],
                        axes: RobotAxes::from_array([v; 4]),
                        ..Default::default()
                    });
                }
            })
        };
        let mut last = 0;
        while !writer.is_finished() {
            let s = cell.read();
            assert!(s.tick >= last);
            last = s.tick;
            let v = s.tick as f64;
            assert_eq!(s.t_s, v);
            assert!(
                s.rod_lengths_m
                    .iter()
                    .chain(&s.axes.to_array())
                    .all(|&x| x == v)
            );
        }
        writer.join().unwrap();
    }
}
