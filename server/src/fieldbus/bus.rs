//! One bus's I/O thread: a current-thread tokio runtime driving a tokio-modbus client (TCP, or RTU
//! on a serial port) at the bus's own cycle. Each cycle, for every drive in turn: the CiA 402
//! master's controlword and target position written and the drive's statusword, position, current
//! and error code read back, in one Modbus "read/write multiple registers" request (function 23)
//! when the register map allows it; then the cycle's samples go to the exchange with their time.
//! A request that does not answer within the timeout, a dropped connection or a protocol error
//! marks that drive; the other drives are still served. A dropped link is reopened before the next
//! drive; so is a TCP connection after a timeout, while an RTU port stays open (a new client on
//! it, whose decoder holds none of the late or corrupt bytes) and discards what waits in its
//! input before each request.

use super::{DriveSample, DriveSpec, Link, Shared};
use robot_core::hardware::cia402::{self, DriveMaster, MODE_PROFILE_POSITION};
use robot_core::hardware::file::{RegisterMap, Transport};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio_modbus::client::{Client, Context, Reader, Writer};
use tokio_modbus::prelude::SlaveContext;
use tokio_modbus::{Slave, SlaveId};

/// How long opening the link may take before the cycle goes on without it, ms (ours).
const CONNECT_TIMEOUT_MS: u64 = 200;

/// The registers one cycle reads (the four read objects' span) and writes (controlword and
/// target position, one span when they are adjacent).
struct Blocks {
    read_start: u16,
    read_len: u16,
    statusword: usize,
    position: usize,
    current: usize,
    error_code: usize,
    controlword: u16,
    target: u16,
    adjacent: bool,
}

impl Blocks {
    fn new(r: &RegisterMap) -> Self {
        let reads = [
            (r.statusword, 1u16),
            (r.position_actual, 2),
            (r.current_actual, 1),
            (r.error_code, 1),
        ];
        let start = reads.iter().map(|(a, _)| *a).min().unwrap_or(0);
        let end = reads.iter().map(|(a, n)| a + n).max().unwrap_or(0);
        Self {
            read_start: start,
            read_len: end - start,
            statusword: usize::from(r.statusword - start),
            position: usize::from(r.position_actual - start),
            current: usize::from(r.current_actual - start),
            error_code: usize::from(r.error_code - start),
            controlword: r.controlword,
            target: r.target_position,
            adjacent: r.target_position == r.controlword + 1,
        }
    }

    fn parse(&self, regs: &[u16]) -> Option<DriveSample> {
        let at = |i: usize| regs.get(i).copied();
        let hi = at(self.position)?;
        let lo = at(self.position + 1)?;
        Some(DriveSample {
            link: Link::Ok,
            statusword: at(self.statusword)?,
            // 32-bit objects: high word first.
            position: ((u32::from(hi) << 16) | u32::from(lo)) as i32,
            current: at(self.current)? as i16,
            error_code: at(self.error_code)?,
            answered_ns: 0,
        })
    }
}

/// High word first.
fn words(v: i32) -> [u16; 2] {
    let v = v as u32;
    [(v >> 16) as u16, v as u16]
}

/// An open serial port, kept across the clients made on it (see [`RtuPort`]).
type SharedSerial = Arc<std::sync::Mutex<tokio_serial::SerialStream>>;

/// Opens the link: a TCP connection, or a client on the RTU port (`serial`, opened here when it
/// is not open yet).
async fn connect(
    transport: &Transport,
    serial: &mut Option<SharedSerial>,
) -> std::io::Result<Context> {
    let open = async {
        match transport {
            Transport::Tcp { address } => {
                let addr = tokio::net::lookup_host(address)
                    .await?
                    .next()
                    .ok_or_else(|| std::io::Error::other(format!("{address}: no address")))?;
                let stream = tokio::net::TcpStream::connect(addr).await?;
                stream.set_nodelay(true)?;
                Ok(tokio_modbus::client::tcp::attach(stream))
            }
            Transport::Rtu { port, baud } => {
                let shared = match serial {
                    Some(s) => s.clone(),
                    None => {
                        let builder = tokio_serial::new(port, *baud);
                        let opened = tokio_serial::SerialStream::open(&builder)
                            .map_err(|e| std::io::Error::other(format!("{port}: {e}")))?;
                        serial
                            .insert(Arc::new(std::sync::Mutex::new(opened)))
                            .clone()
                    }
                };
                Ok(tokio_modbus::client::rtu::attach(RtuPort(shared)))
            }
        }
    };
    tokio::time::timeout(Duration::from_millis(CONNECT_TIMEOUT_MS), open)
        .await
        .map_err(|_| std::io::Error::other("timed out opening the bus"))?
}

/// A serial port as the RTU master uses it: whatever is waiting in the input queue when a request
/// is written is discarded first. An RTU line has no transaction ids: bytes there before a
/// request are a late or corrupt answer to an earlier one (or noise) and would otherwise be read
/// as this request's answer. This is why a timeout on RTU keeps the port open (a reopen would not
/// clear the queue, and on a pseudo-terminal it can end the link). After a timeout the client
/// on it is made anew on the same open port: the old client's decoder may hold the start of a
/// corrupt or late answer, which it would otherwise join to the next answer (and go on timing
/// out every drive after it, the whole cycle). One client at a time uses the port, so the lock
/// is never contended.
struct RtuPort(SharedSerial);

impl RtuPort {
    fn port(&self) -> std::sync::MutexGuard<'_, tokio_serial::SerialStream> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl tokio::io::AsyncRead for RtuPort {
    fn poll_read(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut *self.port()).poll_read(cx, buf)
    }
}

impl tokio::io::AsyncWrite for RtuPort {
    fn poll_write(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        use tokio_serial::SerialPort as _;
        let mut port = self.port();
        // Best effort: a port that cannot flush still carries the request.
        let _ = port.clear(tokio_serial::ClearBuffer::Input);
        std::pin::Pin::new(&mut *port).poll_write(cx, buf)
    }

    fn poll_flush(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut *self.port()).poll_flush(cx)
    }

    fn poll_shutdown(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut *self.port()).poll_shutdown(cx)
    }
}

/// The outcome of one request.
enum Outcome<T> {
    Answered(T),
    Exception(u8),
    /// No answer in time: the link is reopened (a late answer would be taken for the next).
    Timeout,
    /// The link is down.
    Down,
}

async fn call<T>(
    timeout: Duration,
    request: impl std::future::Future<Output = tokio_modbus::Result<T>>,
) -> Outcome<T> {
    match tokio::time::timeout(timeout, request).await {
        Err(_) => Outcome::Timeout,
        Ok(Ok(Ok(v))) => Outcome::Answered(v),
        Ok(Ok(Err(exception))) => Outcome::Exception(u8::from(exception)),
        // A frame that fails its check or does not match the request: no valid answer.
        Ok(Err(tokio_modbus::Error::Protocol(_))) => Outcome::Timeout,
        Ok(Err(tokio_modbus::Error::Transport(e))) => match e.kind() {
            std::io::ErrorKind::InvalidData | std::io::ErrorKind::TimedOut => Outcome::Timeout,
            _ => Outcome::Down,
        },
    }
}

/// Writes a drive's parameters (after every (re)connect: the drive may have been power-cycled).
async fn configure(
    ctx: &mut Context,
    timeout: Duration,
    r: &RegisterMap,
    drive: &DriveSpec,
    watchdog_ms: u32,
) -> Outcome<()> {
    let k = drive.counts_per_unit;
    let velocity = (drive.speed_max * k).round() as i32;
    let accel = (drive.accel_max * k).round().max(1.0) as i32;
    let mut writes: Vec<(u16, Vec<u16>)> = vec![
        (r.modes_of_operation, vec![MODE_PROFILE_POSITION as u16]),
        (r.profile_velocity, words(velocity).to_vec()),
        (r.profile_acceleration, words(accel).to_vec()),
        (r.profile_deceleration, words(accel).to_vec()),
        (r.quick_stop_deceleration, words(accel).to_vec()),
    ];
    if watchdog_ms > 0 {
        writes.push((r.watchdog_ms, vec![watchdog_ms as u16]));
    }
    if let Some((window, timeout_ms)) = drive.following_error {
        writes.push((r.following_error_window, words(window as i32).to_vec()));
        writes.push((r.following_error_timeout, vec![timeout_ms]));
    }
    for (addr, values) in writes {
        match call(timeout, ctx.write_multiple_registers(addr, &values)).await {
            Outcome::Answered(()) => {}
            Outcome::Exception(e) => return Outcome::Exception(e),
            Outcome::Timeout => return Outcome::Timeout,
            Outcome::Down => return Outcome::Down,
        }
    }
    Outcome::Answered(())
}

/// Runs the bus until its `stop` is set; the last cycle quick-stops every drive.
pub fn run(shared: Arc<Shared>, drives: Vec<DriveSpec>, registers: RegisterMap) {
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            tracing::error!(bus = %shared.spec.name, error = %e, "the bus thread has no runtime; its drives read as disconnected");
            return;
        }
    };
    runtime.block_on(cycle_forever(shared, drives, registers));
}

async fn cycle_forever(shared: Arc<Shared>, drives: Vec<DriveSpec>, registers: RegisterMap) {
    let spec = shared.spec.clone();
    let blocks = Blocks::new(&registers);
    let timeout = Duration::from_secs_f64(spec.timeout_ms / 1000.0);
    let period = Duration::from_secs_f64(spec.cycle_ms / 1000.0);
    let n = drives.len();
    // A request that timed out: TCP closes and reopens the connection (it may still be answered
    // there); RTU makes a new client on the port, which stays open, and the next request clears
    // its input (`RtuPort`).
    let mut serial: Option<SharedSerial> = None;
    let mut masters = vec![DriveMaster::new(); n];
    let mut samples = vec![DriveSample::default(); n];
    let mut configured = vec![false; n];
    let mut last_target: Vec<Option<i32>> = vec![None; n];
    let mut targets: Vec<Option<i32>> = vec![None; n];
    let mut ctx: Option<Context> = None;
    // The drives are configured again after the link was down (a drive may have been
    // power-cycled), not after a TCP connection closed only because one answer was late: that
    // drive was answering, and six writes per drive would make the next cycles late too.
    let mut link_was_down = true;
    let mut resets_seen = 0u64;
    let mut next = tokio::time::Instant::now();
    let mut last_cycle = false;
    loop {
        if shared.stop.load(Ordering::Relaxed) {
            last_cycle = true;
        }
        let goal = if last_cycle {
            cia402::Goal::QuickStop
        } else {
            shared.goal()
        };
        let resets = shared.resets.load(Ordering::Relaxed);
        let reset_now = resets != resets_seen;
        resets_seen = resets;
        if let Ok(e) = shared.exchange.lock() {
            targets.copy_from_slice(&e.targets);
        }
        for (i, drive) in drives.iter().enumerate() {
            let m = &mut masters[i];
            m.set_goal(goal);
            if reset_now {
                m.request_fault_reset();
            }
            if ctx.is_none() {
                match connect(&spec.transport, &mut serial).await {
                    Ok(c) => {
                        ctx = Some(c);
                        if link_was_down {
                            configured.iter_mut().for_each(|c| *c = false);
                            link_was_down = false;
                        }
                    }
                    Err(e) => {
                        link_was_down = true;
                        tracing::debug!(bus = %spec.name, error = %e, "bus link down");
                        for s in samples.iter_mut().skip(i) {
                            s.link = Link::Disconnected;
                        }
                        break;
                    }
                }
            }
            let Some(c) = ctx.as_mut() else { break };
            c.set_slave(Slave(drive.unit as SlaveId));
            let mut outcome = Outcome::Answered(());
            if !configured[i] {
                outcome = configure(c, timeout, &registers, drive, spec.watchdog_ms).await;
                configured[i] = matches!(outcome, Outcome::Answered(()));
            }
            if let Outcome::Answered(()) = outcome {
                // Until the loop gives a target, hold where the drive is.
                let target = targets[i].or(last_target[i]).unwrap_or(samples[i].position);
                let out = m.step(samples[i].statusword, target);
                let sent = out.target_position.or(last_target[i]).unwrap_or(target);
                last_target[i] = Some(sent);
                let t = words(sent);
                let answer = if blocks.adjacent {
                    call(
                        timeout,
                        c.read_write_multiple_registers(
                            blocks.read_start,
                            blocks.read_len,
                            blocks.controlword,
                            &[out.controlword, t[0], t[1]],
                        ),
                    )
                    .await
                } else {
                    match call(timeout, c.write_multiple_registers(blocks.target, &t)).await {
                        Outcome::Answered(()) => {
                            call(
                                timeout,
                                c.read_write_multiple_registers(
                                    blocks.read_start,
                                    blocks.read_len,
                                    blocks.controlword,
                                    &[out.controlword],
                                ),
                            )
                            .await
                        }
                        Outcome::Exception(e) => Outcome::Exception(e),
                        Outcome::Timeout => Outcome::Timeout,
                        Outcome::Down => Outcome::Down,
                    }
                };
                samples[i] = match answer {
                    Outcome::Answered(regs) => match blocks.parse(&regs) {
                        Some(s) => DriveSample {
                            answered_ns: shared.now_ns().max(1),
                            ..s
                        },
                        None => DriveSample {
                            link: Link::Timeout,
                            ..samples[i]
                        },
                    },
                    Outcome::Exception(e) => DriveSample {
                        link: Link::Exception(e),
                        ..samples[i]
                    },
                    Outcome::Timeout => {
                        ctx = None;
                        DriveSample {
                            link: Link::Timeout,
                            ..samples[i]
                        }
                    }
                    Outcome::Down => {
                        ctx = None;
                        serial = None;
                        link_was_down = true;
                        DriveSample {
                            link: Link::Disconnected,
                            ..samples[i]
                        }
                    }
                };
            } else {
                let link = match outcome {
                    Outcome::Exception(e) => Link::Exception(e),
                    Outcome::Timeout => Link::Timeout,
                    _ => Link::Disconnected,
                };
                if matches!(link, Link::Disconnected) {
                    ctx = None;
                    serial = None;
                    link_was_down = true;
                } else if matches!(link, Link::Timeout) {
                    ctx = None;
                }
                samples[i].link = link;
            }
        }
        if let Ok(mut e) = shared.exchange.lock() {
            e.samples.copy_from_slice(&samples);
            e.taken_ns = shared.now_ns().max(1);
            e.cycles += 1;
        }
        if last_cycle {
            if let Some(mut c) = ctx.take() {
                let _ = c.disconnect().await;
            }
            return;
        }
        next += period;
        let now = tokio::time::Instant::now();
        if next < now {
            // Behind (a slow bus or a stalled machine): the next cycle starts now.
            next = now;
        }
        tokio::time::sleep_until(next).await;
    }
}
