//! `nursebot-load`: a load generator for a running `nursebot serve`. While it drives whole
//! transfers at real speed over gRPC (lease, start, confirm the sling, heartbeats), it sends a
//! paced mix of reads and commands (heartbeats, plans, kinematics) over REST and gRPC on loopback, then reports throughput,
//! errors, latency and, from the server's `/metrics`, the control loop's deadline misses, p99 tick
//! lateness and telemetry drops over the run.
//!
//! ```sh
//! cargo run --release -- serve &    # note the admin token
//! cargo run --release -p nursebot-tests --bin nursebot-load -- --token nbt_... --rate 2000 --seconds 60
//! ```
//!
//! Exit status 0 when every request succeeded, 1 when any failed, 2 when it could not start.

use clap::Parser;
use nursebot_server::grpc::Bearer;
use nursebot_server::proto::kinematics_client::KinematicsClient;
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_server::proto::{
    AcquireLeaseRequest, CreatePatientRequest, GetStateRequest, LeaseCommand, ListTransfersRequest,
    Phase, PlanTransferRequest, PoseRequest, SetSpeedRequest, StartTransferRequest, Surface,
    SurfaceKind,
};
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tokio::net::TcpStream;
use tonic::transport::Channel;

/// How often the transfer driver heartbeats: well inside the server's 500 ms limit.
const HEARTBEAT_EVERY: Duration = Duration::from_millis(100);
/// How long one request may take before it counts as an error.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);
/// The loop-lateness target the report checks, µs (issue 6).
const LATENESS_P99_TARGET_US: f64 = 1000.0;
/// How long the tool waits, after the load, for the transfer in motion to end by itself. A
/// transfer at real speed takes about 100 s; the tool must not leave the robot paused with a
/// person in the sling when it lets go of the lease.
const FINISH_TIMEOUT: Duration = Duration::from_secs(300);
/// How long the first transfer has to start before the load begins.
const FIRST_TRANSFER_TIMEOUT: Duration = Duration::from_secs(5);

#[derive(Parser, Debug)]
#[command(about = "Drive REST and gRPC load at a running nursebot serve while transfers run")]
struct Args {
    /// REST address of the server.
    #[arg(long, default_value = "127.0.0.1:8080")]
    http: SocketAddr,
    /// gRPC address of the server.
    #[arg(long, default_value = "127.0.0.1:50051")]
    grpc: SocketAddr,
    /// An admin token (or set NURSEBOT_TOKEN).
    #[arg(long, env = "NURSEBOT_TOKEN", hide_env_values = true)]
    token: String,
    /// Requests per second to send, in all (the transfer driver's own calls come on top).
    #[arg(long, default_value_t = 2000.0)]
    rate: f64,
    /// How long to load, s.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Concurrent clients.
    #[arg(long, default_value_t = 128)]
    clients: usize,
    /// Print the report as one JSON object.
    #[arg(long)]
    json: bool,
}

type Authed = nursebot_server::grpc::AuthedChannel;

/// What the clients share.
struct Shared {
    http: SocketAddr,
    token: String,
    lease_id: String,
    /// The newest transfer, for reads of one transfer.
    transfer_id: AtomicI64,
    patient_id: i64,
    stop: AtomicBool,
    /// Planning slots so far, over all clients.
    plan_slots: AtomicU64,
}

/// The request kinds, in the order a client cycles through them: two reads for each command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Op {
    RestState,
    RestTransfers,
    RestTransfer,
    RestPatients,
    GrpcState,
    GrpcTransfers,
    RestHeartbeat,
    GrpcPlan,
    GrpcPose,
    GrpcHeartbeat,
}

/// Of the mix's planning slots, one in this many plans (a plan is seconds of CPU for a whole
/// transfer's check; tablets ask for one before each transfer, not hundreds a second); the rest
/// heartbeat over gRPC.
const PLAN_ONE_IN: u64 = 200;

const MIX: [Op; 9] = [
    Op::RestState,
    Op::GrpcState,
    Op::RestHeartbeat,
    Op::RestTransfer,
    Op::GrpcTransfers,
    Op::GrpcPlan,
    Op::RestTransfers,
    Op::RestPatients,
    Op::GrpcPose,
];

impl Op {
    fn name(self) -> &'static str {
        match self {
            Self::RestState => "REST GET /api/v1/robot/state",
            Self::RestTransfers => "REST GET /api/v1/transfers",
            Self::RestTransfer => "REST GET /api/v1/transfers/{id}",
            Self::RestPatients => "REST GET /api/v1/patients",
            Self::GrpcState => "gRPC RobotControl/GetState",
            Self::GrpcTransfers => "gRPC Records/ListTransfers",
            Self::RestHeartbeat => "REST POST /api/v1/robot/heartbeat",
            Self::GrpcPlan => "gRPC Kinematics/PlanTransfer",
            Self::GrpcPose => "gRPC Kinematics/Pose",
            Self::GrpcHeartbeat => "gRPC RobotControl/Heartbeat",
        }
    }
}

/// One client's tally.
#[derive(Default)]
struct Tally {
    latencies_us: Vec<u32>,
    errors: Vec<String>,
    by_op: std::collections::HashMap<&'static str, u64>,
}

/// A keep-alive HTTP/1.1 connection through hyper's connection API: one connection per load
/// client, held as a tablet holds one, so the figures include no pool's choices.
struct Http {
    sender: hyper::client::conn::http1::SendRequest<String>,
    authority: String,
}

impl Http {
    async fn connect(addr: SocketAddr) -> std::io::Result<Self> {
        let stream = TcpStream::connect(addr).await?;
        stream.set_nodelay(true)?;
        let (sender, connection) =
            hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(stream))
                .await
                .map_err(std::io::Error::other)?;
        // The connection's I/O runs on its own task until either side closes it.
        tokio::spawn(async move {
            let _ = connection.await;
        });
        Ok(Self {
            sender,
            authority: addr.to_string(),
        })
    }

    /// Sends one request and reads the whole response (any framing: length or chunked);
    /// returns the status and body.
    async fn call(
        &mut self,
        method: &str,
        path: &str,
        token: &str,
        body: Option<&str>,
    ) -> std::io::Result<(u16, Vec<u8>)> {
        use http_body_util::BodyExt as _;
        use hyper::header::{AUTHORIZATION, CONTENT_TYPE, HOST};
        self.sender.ready().await.map_err(std::io::Error::other)?;
        let request = hyper::Request::builder()
            .method(method)
            .uri(path)
            .header(HOST, &self.authority)
            .header(AUTHORIZATION, format!("Bearer {token}"))
            .header(CONTENT_TYPE, "application/json")
            .body(body.unwrap_or_default().to_string())
            .map_err(std::io::Error::other)?;
        let response = self
            .sender
            .send_request(request)
            .await
            .map_err(std::io::Error::other)?;
        let status = response.status().as_u16();
        let body = response
            .into_body()
            .collect()
            .await
            .map_err(std::io::Error::other)?
            .to_bytes()
            .to_vec();
        Ok((status, body))
    }
}

/// A metrics page's numbers of interest.
#[derive(Debug, Clone, Default)]
struct LoopMetrics {
    ticks: f64,
    deadline_misses: f64,
    telemetry_dropped: f64,
    /// (upper edge in s, cumulative count).
    lateness: Vec<(f64, f64)>,
}

fn parse_metrics(text: &str) -> LoopMetrics {
    let mut m = LoopMetrics::default();
    for line in text.lines() {
        let Some((name, value)) = line.rsplit_once(' ') else {
            continue;
        };
        let Ok(value) = value.parse::<f64>() else {
            continue;
        };
        match name {
            "nursebot_ticks_total" => m.ticks = value,
            "nursebot_deadline_misses_total" => m.deadline_misses = value,
            "nursebot_telemetry_dropped_total" => m.telemetry_dropped = value,
            _ => {
                if let Some(le) = name
                    .strip_prefix("nursebot_tick_lateness_seconds_bucket{le=\"")
                    .and_then(|r| r.strip_suffix("\"}"))
                {
                    let edge = if le == "+Inf" {
                        f64::INFINITY
                    } else {
                        le.parse().unwrap_or(f64::INFINITY)
                    };
                    m.lateness.push((edge, value));
                }
            }
        }
    }
    m
}

/// The p99 of the lateness observed between two scrapes, as the upper edge of its bucket, µs.
fn lateness_p99_us(before: &LoopMetrics, after: &LoopMetrics) -> f64 {
    let deltas: Vec<(f64, f64)> = after
        .lateness
        .iter()
        .map(|(edge, n)| {
            let was = before
                .lateness
                .iter()
                .find(|(e, _)| e == edge)
                .map_or(0.0, |(_, n)| *n);
            (*edge, n - was)
        })
        .collect();
    let total = deltas.last().map_or(0.0, |(_, n)| *n);
    if total <= 0.0 {
        return 0.0;
    }
    deltas
        .iter()
        .find(|(_, n)| *n >= 0.99 * total)
        .map_or(f64::INFINITY, |(edge, _)| edge * 1e6)
}

async fn scrape(http: SocketAddr, token: &str) -> anyhow::Result<LoopMetrics> {
    let mut c = Http::connect(http).await?;
    let (status, body) = c.call("GET", "/metrics", token, None).await?;
    anyhow::ensure!(status == 200, "GET /metrics answered {status}");
    Ok(parse_metrics(&String::from_utf8_lossy(&body)))
}

fn surface(kind: SurfaceKind) -> Option<Surface> {
    Some(Surface {
        kind: kind as i32,
        seat_height_mm: None,
    })
}

/// The phases a new transfer starts from.
fn ready_for_a_transfer(phase: Phase) -> bool {
    matches!(
        phase,
        Phase::Idle | Phase::Completed | Phase::Aborted | Phase::Recovered
    )
}

/// Runs whole transfers back to back, at real speed. Once told to stop it starts no more, and
/// returns when the one in motion has ended.
async fn drive_transfers(
    shared: Arc<Shared>,
    mut control: RobotControlClient<Authed>,
) -> anyhow::Result<u64> {
    let mut transfers = 0;
    let mut last_beat = Instant::now();
    let mut confirmed = false;
    loop {
        let lease = LeaseCommand {
            lease_id: shared.lease_id.clone(),
        };
        if last_beat.elapsed() >= HEARTBEAT_EVERY {
            control.heartbeat(lease.clone()).await?;
            last_beat = Instant::now();
        }
        let state = control.get_state(GetStateRequest {}).await?.into_inner();
        match Phase::try_from(state.phase).unwrap_or(Phase::Unspecified) {
            phase if ready_for_a_transfer(phase) => {
                if shared.stop.load(Ordering::Relaxed) {
                    return Ok(transfers);
                }
                let reply = control
                    .start_transfer(StartTransferRequest {
                        lease_id: shared.lease_id.clone(),
                        patient_id: shared.patient_id,
                        from: surface(SurfaceKind::Chair),
                        to: surface(SurfaceKind::Bed),
                        distance_m: None,
                    })
                    .await?
                    .into_inner();
                shared
                    .transfer_id
                    .store(reply.transfer_id, Ordering::Relaxed);
                transfers += 1;
                confirmed = false;
            }
            Phase::AwaitingSling if !confirmed => {
                control.confirm_sling(lease).await?;
                confirmed = true;
            }
            Phase::Held | Phase::EmergencyStopped | Phase::Paused => {
                anyhow::bail!(
                    "the robot stopped under load: {} (fault {:?}: {})",
                    state.phase_name,
                    state.fault_code,
                    state.fault_advice
                );
            }
            _ => {}
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

struct Clients {
    control: RobotControlClient<Authed>,
    records: RecordsClient<Authed>,
    kinematics: KinematicsClient<Authed>,
}

async fn one(shared: &Shared, op: Op, http: &mut Http, c: &mut Clients) -> Result<(), String> {
    let token = &shared.token;
    let rest = |r: std::io::Result<(u16, Vec<u8>)>| match r {
        Ok((200, _)) => Ok(()),
        Ok((status, body)) => Err(format!(
            "{status}: {}",
            String::from_utf8_lossy(&body)
                .chars()
                .take(200)
                .collect::<String>()
        )),
        Err(e) => Err(e.to_string()),
    };
    let grpc =
        |r: Result<(), tonic::Status>| r.map_err(|s| format!("{:?}: {}", s.code(), s.message()));
    match op {
        Op::RestState => rest(http.call("GET", "/api/v1/robot/state", token, None).await),
        Op::RestTransfers => rest(
            http.call("GET", "/api/v1/transfers?limit=20", token, None)
                .await,
        ),
        Op::RestTransfer => {
            let id = shared.transfer_id.load(Ordering::Relaxed);
            rest(
                http.call("GET", &format!("/api/v1/transfers/{id}"), token, None)
                    .await,
            )
        }
        Op::RestPatients => rest(http.call("GET", "/api/v1/patients", token, None).await),
        Op::RestHeartbeat => {
            let body = format!("{{\"lease_id\":\"{}\"}}", shared.lease_id);
            rest(
                http.call("POST", "/api/v1/robot/heartbeat", token, Some(&body))
                    .await,
            )
        }
        Op::GrpcHeartbeat => grpc(
            c.control
                .heartbeat(LeaseCommand {
                    lease_id: shared.lease_id.clone(),
                })
                .await
                .map(drop),
        ),
        Op::GrpcState => grpc(c.control.get_state(GetStateRequest {}).await.map(drop)),
        Op::GrpcTransfers => grpc(
            c.records
                .list_transfers(ListTransfersRequest {
                    limit: 20,
                    ..Default::default()
                })
                .await
                .map(drop),
        ),
        Op::GrpcPlan => grpc(
            c.kinematics
                .plan_transfer(PlanTransferRequest {
                    patient_id: 0,
                    height_mm: 1700.0,
                    weight_kg: 70.0,
                    from: surface(SurfaceKind::Wheelchair),
                    to: surface(SurfaceKind::Sofa),
                    distance_m: None,
                })
                .await
                .map(drop),
        ),
        Op::GrpcPose => grpc(
            c.kinematics
                .pose(PoseRequest {
                    x_m: 0.0,
                    z_m: 0.0,
                    pitch_deg: 15.0,
                    yaw_deg: 0.0,
                    payload_kg: 70.0,
                })
                .await
                .map(drop),
        ),
    }
}

/// One client: its share of the rate, on an absolute schedule, cycling through the mix.
async fn client(shared: Arc<Shared>, index: usize, of: usize, per_s: f64, mut c: Clients) -> Tally {
    let mut tally = Tally::default();
    let mut http = match Http::connect(shared.http).await {
        Ok(h) => h,
        Err(e) => {
            tally.errors.push(format!("connecting: {e}"));
            return tally;
        }
    };
    let every = Duration::from_secs_f64(1.0 / per_s);
    // Spread the clients' schedules over one interval.
    let start = Instant::now() + every.mul_f64(index as f64 / of as f64);
    let mut k: u32 = 0;
    while !shared.stop.load(Ordering::Relaxed) {
        let due = start + every * k;
        tokio::time::sleep_until(due.into()).await;
        let mut op = MIX[(index + k as usize) % MIX.len()];
        if op == Op::GrpcPlan
            && !shared
                .plan_slots
                .fetch_add(1, Ordering::Relaxed)
                .is_multiple_of(PLAN_ONE_IN)
        {
            op = Op::GrpcHeartbeat;
        }
        k += 1;
        let t = Instant::now();
        let result = match tokio::time::timeout(
            REQUEST_TIMEOUT,
            one(&shared, op, &mut http, &mut c),
        )
        .await
        {
            Ok(r) => r,
            Err(_) => Err("timed out".into()),
        };
        match result {
            Ok(()) => {
                tally
                    .latencies_us
                    .push(t.elapsed().as_micros().min(u128::from(u32::MAX)) as u32);
                *tally.by_op.entry(op.name()).or_insert(0) += 1;
            }
            Err(e) => {
                if tally.errors.len() < 20 {
                    tally.errors.push(format!("{}: {e}", op.name()));
                } else {
                    tally.errors.push(String::new());
                }
                // A broken connection is not reused.
                if let Ok(h) = Http::connect(shared.http).await {
                    http = h;
                }
            }
        }
    }
    tally
}

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let args = Args::parse();
    match run(args).await {
        Ok(true) => std::process::ExitCode::SUCCESS,
        Ok(false) => std::process::ExitCode::from(1),
        Err(e) => {
            eprintln!("nursebot-load: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

async fn run(args: Args) -> anyhow::Result<bool> {
    use anyhow::Context;
    anyhow::ensure!(
        args.rate > 0.0 && args.rate <= 1.0e6,
        "--rate must be above 0 and at most 1000000 requests/s"
    );
    anyhow::ensure!(
        args.seconds > 0.0 && args.seconds <= 86_400.0,
        "--seconds must be above 0 and at most 86400"
    );
    anyhow::ensure!(
        (1..=4096).contains(&args.clients),
        "--clients must be 1 to 4096"
    );
    let bearer = Bearer::new(&args.token).context("--token is not a valid header value")?;
    let channel = Channel::from_shared(format!("http://{}", args.grpc))?
        .connect()
        .await
        .with_context(|| format!("connecting to gRPC at {}", args.grpc))?;
    let mut control = RobotControlClient::with_interceptor(channel.clone(), bearer.clone());
    let mut records = RecordsClient::with_interceptor(channel.clone(), bearer.clone());
    let mut sim = SimulationClient::with_interceptor(channel.clone(), bearer.clone());
    // The tool drives its own transfers from rest; it does not take over one in progress.
    let state = control
        .get_state(GetStateRequest {})
        .await
        .context("reading the robot's state")?
        .into_inner();
    let phase = Phase::try_from(state.phase).unwrap_or(Phase::Unspecified);
    anyhow::ensure!(
        ready_for_a_transfer(phase),
        "the robot is {} (stage {}), not ready for a new transfer: finish, abort or recover \
         the one in progress first",
        state.phase_name,
        state.stage
    );
    // Transfers at real speed: the loop's timing under load is what is measured.
    sim.set_speed(SetSpeedRequest {
        factor: 1.0,
        as_fast_as_possible: false,
    })
    .await
    .context("setting the simulation speed to real time")?;
    let patient = records
        .create_patient(CreatePatientRequest {
            ward_code: "LOAD-1".into(),
            height_mm: 1700.0,
            weight_kg: 70.0,
        })
        .await
        .context("creating the load patient")?
        .into_inner();
    let lease = control
        .acquire_lease(AcquireLeaseRequest {
            holder: "nursebot-load".into(),
            take_over: false,
            reason: String::new(),
        })
        .await
        .context("taking the lease (is another client holding it?)")?
        .into_inner();
    let shared = Arc::new(Shared {
        http: args.http,
        token: args.token.clone(),
        lease_id: lease.lease_id.clone(),
        transfer_id: AtomicI64::new(0),
        patient_id: patient.id,
        stop: AtomicBool::new(false),
        plan_slots: AtomicU64::new(0),
    });
    let driver = tokio::spawn(drive_transfers(shared.clone(), control.clone()));
    // Let the first transfer start so every read has something to read.
    let until = Instant::now() + FIRST_TRANSFER_TIMEOUT;
    while shared.transfer_id.load(Ordering::Relaxed) == 0 {
        if driver.is_finished() || Instant::now() >= until {
            shared.stop.store(true, Ordering::Relaxed);
            let why = match tokio::time::timeout(Duration::from_secs(1), driver).await {
                Ok(Ok(Err(e))) => format!("{e:#}"),
                _ => format!("none within {FIRST_TRANSFER_TIMEOUT:?}"),
            };
            anyhow::bail!("the first transfer did not start: {why}");
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    let before = scrape(args.http, &args.token).await?;
    let started = Instant::now();
    let per_client = args.rate / args.clients as f64;
    // A few gRPC connections, shared by the clients as a real fleet of scripts would.
    let mut channels = Vec::new();
    for _ in 0..4 {
        channels.push(
            Channel::from_shared(format!("http://{}", args.grpc))?
                .connect()
                .await?,
        );
    }
    let mut tasks = Vec::new();
    for i in 0..args.clients {
        let ch = channels[i % channels.len()].clone();
        let c = Clients {
            control: RobotControlClient::with_interceptor(ch.clone(), bearer.clone()),
            records: RecordsClient::with_interceptor(ch.clone(), bearer.clone()),
            kinematics: KinematicsClient::with_interceptor(ch, bearer.clone()),
        };
        tasks.push(tokio::spawn(client(
            shared.clone(),
            i,
            args.clients,
            per_client,
            c,
        )));
    }
    tokio::time::sleep(Duration::from_secs_f64(args.seconds)).await;
    shared.stop.store(true, Ordering::Relaxed);
    let mut all = Tally::default();
    for t in tasks {
        if let Ok(t) = t.await {
            all.latencies_us.extend(t.latencies_us);
            all.errors.extend(t.errors);
            for (k, v) in t.by_op {
                *all.by_op.entry(k).or_insert(0) += v;
            }
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    let after = scrape(args.http, &args.token).await?;
    if !driver.is_finished() {
        // The figures are taken; the simulated robot may now finish the transfer at full speed
        // (a real backend refuses, and the tool waits at real speed).
        let fast = sim
            .set_speed(SetSpeedRequest {
                factor: 1.0,
                as_fast_as_possible: true,
            })
            .await
            .is_ok();
        eprintln!(
            "nursebot-load: the load is over; waiting for transfer {} to end{} before letting go of the lease",
            shared.transfer_id.load(Ordering::Relaxed),
            if fast {
                ", as fast as the simulation runs,"
            } else {
                ""
            }
        );
    }
    let transfers = match tokio::time::timeout(FINISH_TIMEOUT, driver).await {
        Ok(Ok(Ok(n))) => Ok(n),
        Ok(Ok(Err(e))) => Err(format!("{e:#}")),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => Err(format!(
            "transfer {} had not ended {FINISH_TIMEOUT:?} after the load",
            shared.transfer_id.load(Ordering::Relaxed)
        )),
    };
    // Back to real time, as the tool set it; the robot is left as the report says.
    let _ = sim
        .set_speed(SetSpeedRequest {
            factor: 1.0,
            as_fast_as_possible: false,
        })
        .await;
    let left_in = control
        .get_state(GetStateRequest {})
        .await
        .map(|s| s.into_inner().phase_name)
        .unwrap_or_else(|e| format!("unknown ({})", e.message()));
    let _ = control
        .release_lease(LeaseCommand {
            lease_id: lease.lease_id,
        })
        .await;

    all.latencies_us.sort_unstable();
    let pct = |p: f64| {
        all.latencies_us
            .get(
                ((all.latencies_us.len() as f64 * p) as usize)
                    .min(all.latencies_us.len().saturating_sub(1)),
            )
            .copied()
            .unwrap_or(0)
    };
    let ok = all.latencies_us.len() as u64;
    let errors = all.errors.len() as u64;
    let p99_lateness_us = lateness_p99_us(&before, &after);
    let misses = after.deadline_misses - before.deadline_misses;
    let report = serde_json::json!({
        "seconds": elapsed,
        "requests_ok": ok,
        "errors": errors,
        "requests_per_s": ok as f64 / elapsed,
        "latency_us": {"p50": pct(0.50), "p99": pct(0.99), "max": all.latencies_us.last().copied().unwrap_or(0)},
        "by_request": all.by_op,
        "first_errors": all.errors.iter().filter(|e| !e.is_empty()).take(10).collect::<Vec<_>>(),
        "transfers_started": transfers.as_ref().ok(),
        "transfer_driver_error": transfers.as_ref().err(),
        "robot_left": left_in,
        "control_loop": {
            "ticks": after.ticks - before.ticks,
            "deadline_misses": misses,
            "tick_lateness_p99_us": p99_lateness_us,
            "telemetry_dropped": after.telemetry_dropped - before.telemetry_dropped,
        },
    });
    if args.json {
        println!("{report}");
    } else {
        println!(
            "{ok} requests in {elapsed:.1} s = {:.0} requests/s, {errors} errors; latency p50 {} us, p99 {} us",
            ok as f64 / elapsed,
            pct(0.50),
            pct(0.99)
        );
        let mut ops: Vec<_> = all.by_op.iter().collect();
        ops.sort();
        for (name, n) in ops {
            println!("  {name}: {n}");
        }
        for e in all.errors.iter().filter(|e| !e.is_empty()).take(10) {
            println!("  error: {e}");
        }
        match &transfers {
            Ok(n) => println!("transfers started while loaded: {n}"),
            Err(e) => println!("the transfer driver failed: {e}"),
        }
        println!("the robot was left {left_in}");
        println!(
            "control loop: {} ticks, {misses} deadline misses, p99 tick lateness {p99_lateness_us} us (target {LATENESS_P99_TARGET_US} us), {} telemetry samples dropped",
            after.ticks - before.ticks,
            after.telemetry_dropped - before.telemetry_dropped
        );
    }
    Ok(errors == 0 && transfers.is_ok())
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAGE: &str = "nursebot_ticks_total 5000\nnursebot_deadline_misses_total 2\nnursebot_telemetry_dropped_total 0\nnursebot_tick_lateness_seconds_bucket{le=\"0.00001\"} 4000\nnursebot_tick_lateness_seconds_bucket{le=\"0.001\"} 4990\nnursebot_tick_lateness_seconds_bucket{le=\"+Inf\"} 5000\n";

    #[test]
    fn the_metrics_page_gives_the_loop_counters() {
        let m = parse_metrics(PAGE);
        assert_eq!((m.ticks, m.deadline_misses), (5000.0, 2.0));
        assert_eq!(m.lateness.len(), 3);
    }

    #[test]
    fn the_p99_comes_from_the_lateness_seen_between_scrapes() {
        let before = parse_metrics(PAGE);
        // 1000 more ticks, all within 10 µs.
        let after = parse_metrics(
            "nursebot_ticks_total 6000\nnursebot_tick_lateness_seconds_bucket{le=\"0.00001\"} 5000\nnursebot_tick_lateness_seconds_bucket{le=\"0.001\"} 5990\nnursebot_tick_lateness_seconds_bucket{le=\"+Inf\"} 6000\n",
        );
        assert_eq!(lateness_p99_us(&before, &after), 10.0);
        // Without a change there is nothing to report.
        assert_eq!(lateness_p99_us(&before, &before), 0.0);
    }
}
