//! The bus-cycle bench (issue 14): one read+write round trip per drive, and a whole cycle of
//! every drive, against the drive simulator (tests/drive_sim/) over Modbus TCP on loopback and
//! Modbus RTU on a socat pseudo-terminal pair at 19 200 and 115 200 baud. Each round trip is the
//! request the bus thread sends every cycle (`server/src/fieldbus/bus.rs`): one
//! read/write-multiple-registers (function 23) on the default register map, controlword and
//! target position written, statusword, position, current and error code read.
//!
//! A pseudo-terminal does not pace bytes at its baud rate, so the RTU figures are the software's
//! (client, pty, simulator); the line's own time at each baud is printed beside them, computed
//! from the frames' lengths. Each figure is taken with the measuring thread at normal
//! scheduling and under SCHED_FIFO (as the server's bus threads run with
//! `bus.NAME.realtime_priority`), to show what a busy machine does to a bus cycle.
//!
//! `cargo run --release -p nursebot-tests --bin nursebot-bus-bench -- --round-trips 2000`
//! (root or CAP_SYS_NICE for the SCHED_FIFO rows; without it they are skipped).

use clap::Parser;
use nursebot_tests::drive_sim::{BUS_REALTIME_PRIORITY, DriveSim, REALTIME_PRIORITY};
use robot_core::hardware::file::RegisterMap;
use std::time::{Duration, Instant};
use tokio_modbus::client::{Context, Reader};
use tokio_modbus::prelude::SlaveContext;
use tokio_modbus::{Slave, SlaveId};

/// Drives on the bus: the four rods.
const DRIVES: u8 = 4;
/// A request's timeout in the bench, ms (a request that misses it is counted, not timed).
const TIMEOUT_MS: u64 = 500;
/// Bits on the line per byte in 8N1 (start, 8 data, stop).
const BITS_PER_BYTE: f64 = 10.0;
/// Modbus RTU's silent interval between frames: 3.5 characters, and fixed at 1.75 ms above
/// 19 200 baud (Modbus over serial line, 2.5.1.1).
const SILENT_CHARS: f64 = 3.5;
/// The fixed silent interval above 19 200 baud, ms.
const SILENT_FIXED_MS: f64 = 1.75;
/// The request's length on an RTU line, bytes: unit, function, read address and count, write
/// address and count, byte count, three registers, CRC.
const REQUEST_BYTES: f64 = 1.0 + 1.0 + 4.0 + 4.0 + 1.0 + 6.0 + 2.0;
/// The answer's length, bytes: unit, function, byte count, five registers, CRC.
const ANSWER_BYTES: f64 = 1.0 + 1.0 + 1.0 + 10.0 + 2.0;

#[derive(Parser)]
#[command(about = "Times Modbus round trips and bus cycles against the drive simulator")]
struct Args {
    /// Round trips per drive (and cycles) per row.
    #[arg(long, default_value_t = 2000)]
    round_trips: usize,
}

/// Percentiles of a set of durations, µs.
fn summary(mut v: Vec<Duration>) -> String {
    if v.is_empty() {
        return "no answers".into();
    }
    v.sort();
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize].as_secs_f64() * 1e6;
    format!(
        "median {:>7.0} µs  p99 {:>7.0} µs  max {:>7.0} µs  (n {})",
        at(0.5),
        at(0.99),
        at(1.0),
        v.len()
    )
}

/// The line's time for one drive's round trip at `baud`, ms: both frames and a silent
/// interval after each.
fn line_ms(baud: u32) -> f64 {
    let char_ms = BITS_PER_BYTE / f64::from(baud) * 1000.0;
    let silent = if baud > 19_200 {
        SILENT_FIXED_MS
    } else {
        SILENT_CHARS * char_ms
    };
    (REQUEST_BYTES + ANSWER_BYTES) * char_ms + 2.0 * silent
}

/// One drive's round trip, as the bus thread makes it.
async fn round_trip(ctx: &mut Context, r: &RegisterMap, unit: u8) -> Option<Duration> {
    ctx.set_slave(Slave(unit as SlaveId));
    let start = Instant::now();
    // Controlword 0 (disable voltage: the drive stays in switch on disabled) and a target.
    let request = ctx.read_write_multiple_registers(r.statusword, 5, r.controlword, &[0, 0, 0]);
    match tokio::time::timeout(Duration::from_millis(TIMEOUT_MS), request).await {
        Ok(Ok(Ok(_))) => Some(start.elapsed()),
        _ => None,
    }
}

/// Times `n` round trips to drive 1, then `n` cycles of every drive; prints both.
async fn measure(label: &str, mut ctx: Context, n: usize) {
    let r = RegisterMap::DEFAULT;
    // Warm up (connections, the simulator's first requests).
    for unit in 1..=DRIVES {
        round_trip(&mut ctx, &r, unit).await;
    }
    let mut one = Vec::with_capacity(n);
    let mut missed = 0usize;
    for _ in 0..n {
        match round_trip(&mut ctx, &r, 1).await {
            Some(d) => one.push(d),
            None => missed += 1,
        }
    }
    let mut cycles = Vec::with_capacity(n);
    for _ in 0..n {
        let start = Instant::now();
        let mut all = true;
        for unit in 1..=DRIVES {
            all &= round_trip(&mut ctx, &r, unit).await.is_some();
        }
        if all {
            cycles.push(start.elapsed());
        } else {
            missed += 1;
        }
    }
    println!("{label}");
    println!("  one drive's round trip:  {}", summary(one));
    println!("  a cycle of {DRIVES} drives:     {}", summary(cycles));
    if missed > 0 {
        println!("  {missed} requests or cycles missed the {TIMEOUT_MS} ms timeout");
    }
}

/// Runs `body` on a current-thread runtime on a thread of its own (as a bus thread), under
/// SCHED_FIFO when `realtime`; false when that priority was refused.
fn on_a_bus_thread<F>(realtime: bool, body: F) -> bool
where
    F: FnOnce() -> std::pin::Pin<Box<dyn std::future::Future<Output = ()>>> + Send + 'static,
{
    std::thread::spawn(move || {
        if realtime
            && let Err(e) =
                nursebot_server::realtime::make_current_thread_realtime(BUS_REALTIME_PRIORITY)
        {
            eprintln!("SCHED_FIFO refused ({e}): row skipped");
            return false;
        }
        match tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        {
            Ok(rt) => {
                rt.block_on(body());
                true
            }
            Err(e) => {
                eprintln!("no runtime: {e}");
                false
            }
        }
    })
    .join()
    .unwrap_or(false)
}

fn scheduling(realtime: bool) -> String {
    if realtime {
        format!("SCHED_FIFO {BUS_REALTIME_PRIORITY}")
    } else {
        "normal scheduling".into()
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let n = args.round_trips;
    let drives: Vec<(u8, i32)> = (1..=DRIVES).map(|u| (u, 0)).collect();
    let uptime = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "bus bench: {n} round trips per row; load average {}",
        uptime
            .split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );

    // The simulator at normal scheduling, then under SCHED_FIFO (as the tests run it): which
    // side of the wire a busy machine delays.
    for (sim_priority, realtime) in [
        (0, false),
        (0, true),
        (REALTIME_PRIORITY, false),
        (REALTIME_PRIORITY, true),
    ] {
        let sim = DriveSim::tcp_at(&drives, sim_priority);
        let port = sim.tcp_port.expect("a TCP port");
        let sim_scheduling = if sim_priority == 0 {
            "normal scheduling".to_string()
        } else {
            format!("SCHED_FIFO {sim_priority}")
        };
        let label = format!(
            "Modbus TCP, loopback: bench thread {}, simulator {sim_scheduling}",
            scheduling(realtime)
        );
        on_a_bus_thread(realtime, move || {
            Box::pin(async move {
                match tokio::net::TcpStream::connect(("127.0.0.1", port)).await {
                    Ok(stream) => {
                        let _ = stream.set_nodelay(true);
                        measure(&label, tokio_modbus::client::tcp::attach(stream), n).await;
                    }
                    Err(e) => eprintln!("{label}: {e}"),
                }
            })
        });
        drop(sim);
    }

    for baud in [19_200u32, 115_200] {
        let dir = nursebot_tests::TempDir::new("bus-bench-rtu");
        let sim = DriveSim::rtu(&drives, baud, dir.path());
        let port = sim.rtu_robot_end.clone().expect("a pty");
        println!(
            "Modbus RTU at {baud} baud: the line's own time, computed, {:.2} ms a drive, {:.1} ms a cycle of {DRIVES}",
            line_ms(baud),
            line_ms(baud) * f64::from(DRIVES)
        );
        for realtime in [false, true] {
            let label = format!(
                "Modbus RTU, socat pty ({baud} baud set, not paced): bench thread {}, simulator SCHED_FIFO {REALTIME_PRIORITY}",
                scheduling(realtime)
            );
            let port = port.clone();
            on_a_bus_thread(realtime, move || {
                Box::pin(async move {
                    let builder = tokio_serial::new(port.to_string_lossy(), baud);
                    match tokio_serial::SerialStream::open(&builder) {
                        Ok(serial) => {
                            measure(&label, tokio_modbus::client::rtu::attach(serial), n).await
                        }
                        Err(e) => eprintln!("{label}: {e}"),
                    }
                })
            });
        }
        drop(sim);
    }
    Ok(())
}
