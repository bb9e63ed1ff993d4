//! `nursebot-stall-probe`: how often the machine itself stops a running thread. One thread reads
//! the monotonic clock in a tight loop (optionally under SCHED_FIFO, like the control loop) and
//! counts the gaps between consecutive reads, with the hypervisor's steal time from /proc/stat.
//! No nursebot code runs, so a gap longer than the control period here is a deadline miss the
//! server could not have avoided: the floor under the load test's miss count.

use anyhow::Context;
use clap::Parser;
use nursebot_server::realtime::make_current_thread_realtime;
use std::time::{Duration, Instant};

/// Gap thresholds reported, µs. 1000 µs is the control period (system.md: 1 kHz loop), so gaps
/// above it are what the load test counts as deadline misses.
const THRESHOLDS_US: [u64; 5] = [100, 500, 1_000, 5_000, 10_000];

/// Counts the stalls of a spinning thread.
#[derive(Debug, Parser)]
#[command(name = "nursebot-stall-probe", version, about)]
struct Args {
    /// How long to spin, s.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// SCHED_FIFO priority of the spinning thread (1–99; 0 leaves it ordinary). Needs root or
    /// CAP_SYS_NICE.
    #[arg(long, default_value_t = 50)]
    priority: u8,
}

/// Steal time of all CPUs so far, in clock ticks (the 8th field of /proc/stat's `cpu` line).
fn steal_ticks() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    stat.lines()
        .find(|l| l.starts_with("cpu "))?
        .split_whitespace()
        .nth(8)?
        .parse()
        .ok()
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    anyhow::ensure!(
        args.seconds.is_finite() && (0.1..=3600.0).contains(&args.seconds),
        "--seconds must be between 0.1 and 3600, not {}",
        args.seconds
    );
    anyhow::ensure!(
        args.priority <= 99,
        "--priority must be 0 (ordinary) to 99, not {}",
        args.priority
    );
    let run = Duration::from_secs_f64(args.seconds);
    // Spin for 80% of a second at a time and sleep the rest: a SCHED_FIFO thread that spins
    // continuously is stopped by the kernel's real-time throttling (950 ms of every second),
    // which would count as a stall of the probe's own making.
    let spin_slice = Duration::from_millis(800);
    let pause = Duration::from_millis(200);
    let report = std::thread::spawn(move || -> Result<_, String> {
        make_current_thread_realtime(args.priority)?;
        let steal_before = steal_ticks();
        let mut counts = [0u64; THRESHOLDS_US.len()];
        let mut max_gap = Duration::ZERO;
        let mut spun = Duration::ZERO;
        let started = Instant::now();
        while started.elapsed() < run {
            let slice_start = Instant::now();
            let mut last = slice_start;
            while last.duration_since(slice_start) < spin_slice {
                let now = Instant::now();
                let gap = now.duration_since(last);
                let gap_us = gap.as_micros() as u64;
                for (count, threshold) in counts.iter_mut().zip(THRESHOLDS_US) {
                    if gap_us >= threshold {
                        *count += 1;
                    }
                }
                max_gap = max_gap.max(gap);
                last = now;
            }
            spun += last.duration_since(slice_start);
            std::thread::sleep(pause);
        }
        Ok((counts, max_gap, spun, steal_before, steal_ticks()))
    })
    .join()
    .map_err(|_| anyhow::anyhow!("the probe thread panicked"))?;
    let (counts, max_gap, spun, steal_before, steal_after) = report
        .map_err(anyhow::Error::msg)
        .context("setting the probe thread's real-time priority")?;
    println!(
        "spun {:.1} s (priority {}); longest gap {:.3} ms",
        spun.as_secs_f64(),
        args.priority,
        max_gap.as_secs_f64() * 1e3
    );
    for (count, threshold) in counts.iter().zip(THRESHOLDS_US) {
        println!(
            "gaps >= {:>6} µs: {count:>6}  ({:.2} per minute of spinning)",
            threshold,
            *count as f64 * 60.0 / spun.as_secs_f64().max(f64::EPSILON)
        );
    }
    if let (Some(before), Some(after)) = (steal_before, steal_after) {
        println!(
            "steal time during the run: {} clock ticks (all CPUs)",
            after.saturating_sub(before)
        );
    }
    Ok(())
}
