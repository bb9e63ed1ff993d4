//! API benchmarks (a bench binary; `cargo bench -p nursebot-server --bench api`), measured side by
//! side in one run on this machine:
//!
//! 1. REST `GET /api/v1/transfers/{id}` against an axum hello-world returning the same bytes (the
//!    body and the API headers);
//! 2. where 1 loses: `/healthz` (every layer, no token, no handler work) against a hello-world of
//!    the same two bytes; the rest of 1's gap is the token and role check and the handler;
//! 3. gRPC `RobotControl/GetState` against a bare tonic server answering `GetState` with a
//!    pre-built copy of the server's own reply (the same bytes; the same token sent to both), and
//!    that bare `GetState` against the bare server's `grpc.health.v1.Health/Check` (what the
//!    larger reply costs);
//! 4. the control loop's tick lateness and deadline misses while 1-3 load the API;
//! 5. telemetry ingestion through the server's recorder path (`Db::insert_telemetry`, batches of
//!    one batch interval) against raw batched inserts of the same rows.
//!
//! Each baseline is served through the server's own transport (its guarded listener and socket
//! settings) and every HTTP request goes through the same hyper client. The sides of a
//! comparison run in alternating rounds, so a busy machine slows each alike; each line gives the
//! throughput ratio over all rounds, its range over single rounds, and the CPU time the runtime's
//! threads spent per request on each side (which does not depend on how much of a shared machine
//! the bench got).
//!
//! `NURSEBOT_BENCH_SECONDS` sets each side's time in all (default 5), `NURSEBOT_BENCH_ROUNDS` the
//! rounds it is split into (default 5); `NURSEBOT_BENCH_CONNECTIONS` the concurrent clients
//! (default 16); `NURSEBOT_BENCH_SPIN_US` and `NURSEBOT_BENCH_PRIORITY` override the robot file's
//! `control.spin_us` and `control.realtime_priority`. `NURSEBOT_BENCH_ONESHOT=<n>` runs instead
//! `n` detail requests through the server's router and `n` through the hello-world's in process,
//! for counting instructions with callgrind (see `oneshot_phase`).

use axum::serve::ListenerExt as _;
use nursebot_server::app::{Application, ServeConfig};
use nursebot_server::auth::Role;
use nursebot_server::connections::{GuardedListener, Limits, MAX_STREAMS_PER_CONNECTION, Protocol};
use nursebot_server::db::{Db, StoredAxes, TelemetryRow};
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::{GetStateRequest, RobotState};
use nursebot_server::robot::RobotConfig;
use robot_core::config::{MechanismParams, RobotParams};
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tokio::net::TcpStream;

fn seconds() -> f64 {
    std::env::var("NURSEBOT_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5.0)
}

fn connections() -> usize {
    std::env::var("NURSEBOT_BENCH_CONNECTIONS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(16)
}

/// What one side of a comparison did over all its rounds.
#[derive(Default)]
struct Sample {
    latencies: Vec<Duration>,
    errors: u64,
    elapsed_s: f64,
    /// CPU time of the runtime's threads during its rounds (`None` where Linux's per-thread
    /// `schedstat` cannot be read).
    cpu_s: Option<f64>,
    /// Requests per second in each round.
    round_rates: Vec<f64>,
}

impl Sample {
    fn per_s(&self) -> f64 {
        self.latencies.len() as f64 / self.elapsed_s.max(1e-9)
    }

    /// CPU per answered request, µs.
    fn cpu_us(&self) -> Option<f64> {
        self.cpu_s
            .map(|c| 1e6 * c / (self.latencies.len() as f64).max(1.0))
    }

    fn describe(&mut self) -> String {
        self.latencies.sort();
        let pct = |p: f64| {
            let l = &self.latencies;
            l.get(((l.len() as f64 * p) as usize).min(l.len().saturating_sub(1)))
                .map_or(0.0, |d| d.as_secs_f64() * 1e6)
        };
        format!(
            "{:.0} req/s (p50 {:.0} us, p99 {:.0} us, {} errors)",
            self.per_s(),
            pct(0.50),
            pct(0.99),
            self.errors
        )
    }
}

/// CPU time so far of the tokio runtime's threads, s: the servers' and the bench clients' tasks,
/// both sides of every comparison alike, without the control loop's and the recorders' threads
/// (which run the same in every phase). From Linux's per-thread `schedstat` (ns on the CPU).
fn runtime_cpu_s() -> Option<f64> {
    let mut ns = 0u64;
    for task in std::fs::read_dir("/proc/self/task").ok()? {
        let dir = task.ok()?.path();
        let comm = std::fs::read_to_string(dir.join("comm")).unwrap_or_default();
        if comm.starts_with("tokio-rt-worker") || comm.starts_with("tokio-runtime-w") {
            let stat = std::fs::read_to_string(dir.join("schedstat")).ok()?;
            ns += stat.split_whitespace().next()?.parse::<u64>().ok()?;
        }
    }
    Some(ns as f64 / 1e9)
}

/// One side of a comparison: loads its server for the time given, returning the latency of each
/// answered request and the errors.
type Side<'a> = Box<
    dyn Fn(Duration) -> std::pin::Pin<Box<dyn Future<Output = (Vec<Duration>, u64)> + Send + 'a>>
        + 'a,
>;

/// Runs the sides in alternating rounds (`NURSEBOT_BENCH_ROUNDS`, each side `seconds()` in all),
/// the order rotated every round, so each side sees the machine's load as the others do and no
/// side always runs first.
async fn rounds(sides: &[Side<'_>]) -> Vec<Sample> {
    let rounds = std::env::var("NURSEBOT_BENCH_ROUNDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5usize)
        .max(1);
    let each = Duration::from_secs_f64(seconds() / rounds as f64);
    let mut out: Vec<Sample> = sides.iter().map(|_| Sample::default()).collect();
    for s in &mut out {
        s.cpu_s = Some(0.0);
    }
    for r in 0..rounds {
        for k in 0..sides.len() {
            let i = (k + r) % sides.len();
            let (cpu, t) = (runtime_cpu_s(), Instant::now());
            let (latencies, errors) = sides[i](each).await;
            let elapsed_s = t.elapsed().as_secs_f64();
            let used = runtime_cpu_s().zip(cpu).map(|(b, a)| (b - a).max(0.0));
            let s = &mut out[i];
            s.round_rates.push(latencies.len() as f64 / elapsed_s);
            s.cpu_s = s.cpu_s.zip(used).map(|(a, b)| a + b);
            s.elapsed_s += elapsed_s;
            s.errors += errors;
            s.latencies.extend(latencies);
        }
    }
    out
}

/// A keep-alive HTTP/1.1 connection through hyper's connection API, the same client for the
/// server and its baseline. (`nursebot-load` opens its connections the same way; the bench
/// lives in the server crate, which cannot depend on the tests crate that holds that one.)
type Http = hyper::client::conn::http1::SendRequest<http_body_util::Empty<hyper::body::Bytes>>;

async fn http_connect(addr: SocketAddr) -> std::io::Result<Http> {
    let stream = TcpStream::connect(addr).await?;
    stream.set_nodelay(true)?;
    let (sender, connection) =
        hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(stream))
            .await
            .map_err(std::io::Error::other)?;
    tokio::spawn(async move {
        let _ = connection.await;
    });
    Ok(sender)
}

/// One GET on the connection, its body read to the end; returns the status.
async fn get(http: &mut Http, host: &str, path: &str, token: &str) -> std::io::Result<u16> {
    use http_body_util::BodyExt as _;
    http.ready().await.map_err(std::io::Error::other)?;
    let request = hyper::Request::get(path)
        .header(hyper::header::HOST, host)
        .header(hyper::header::AUTHORIZATION, format!("Bearer {token}"))
        .body(http_body_util::Empty::new())
        .map_err(std::io::Error::other)?;
    let response = http
        .send_request(request)
        .await
        .map_err(std::io::Error::other)?;
    let status = response.status().as_u16();
    response
        .into_body()
        .collect()
        .await
        .map_err(std::io::Error::other)?;
    Ok(status)
}

/// `connections()` keep-alive clients sending GET `path` to `addr` for `length`.
fn http_side<'a>(addr: SocketAddr, path: &'a str, token: &'a str) -> Side<'a> {
    Box::new(move |length| Box::pin(http_load(addr, path.into(), token.into(), length)))
}

async fn http_load(
    addr: SocketAddr,
    path: String,
    token: String,
    length: Duration,
) -> (Vec<Duration>, u64) {
    let stop = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    for _ in 0..connections() {
        let (stop, path, token) = (stop.clone(), path.clone(), token.clone());
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut errors = 0;
            let Ok(mut s) = http_connect(addr).await else {
                return (lat, 1);
            };
            let host = addr.to_string();
            while !stop.load(Ordering::Relaxed) {
                let t = Instant::now();
                match get(&mut s, &host, &path, &token).await {
                    Ok(200) => lat.push(t.elapsed()),
                    _ => errors += 1,
                }
            }
            (lat, errors)
        }));
    }
    collect(tasks, stop, length).await
}

/// Stops the clients after `length` and gathers what they measured.
async fn collect(
    tasks: Vec<tokio::task::JoinHandle<(Vec<Duration>, u64)>>,
    stop: Arc<AtomicBool>,
    length: Duration,
) -> (Vec<Duration>, u64) {
    tokio::time::sleep(length).await;
    stop.store(true, Ordering::Relaxed);
    let mut all = Vec::new();
    let mut errors = 0;
    for t in tasks {
        if let Ok((l, e)) = t.await {
            all.extend(l);
            errors += e;
        }
    }
    (all, errors)
}

/// `connections()` concurrent tasks making `call` for `length`.
fn grpc_side<'a, F, Fut>(call: F) -> Side<'a>
where
    F: Fn() -> Fut + Send + Sync + 'static + Clone,
    Fut: Future<Output = bool> + Send + 'static,
{
    Box::new(move |length| {
        let call = call.clone();
        Box::pin(async move {
            let stop = Arc::new(AtomicBool::new(false));
            let mut tasks = Vec::new();
            for _ in 0..connections() {
                let (stop, call) = (stop.clone(), call.clone());
                tasks.push(tokio::spawn(async move {
                    let mut lat = Vec::new();
                    let mut errors = 0;
                    while !stop.load(Ordering::Relaxed) {
                        let t = Instant::now();
                        if call().await {
                            lat.push(t.elapsed());
                        } else {
                            errors += 1;
                        }
                    }
                    (lat, errors)
                }));
            }
            collect(tasks, stop, length).await
        })
    })
}

/// One comparison's line: each side's throughput and latency, the throughput ratio over all
/// rounds with its range over single rounds, and the CPU per request.
fn print(name: &str, ours: &mut Sample, base: &mut Sample) {
    let ratio = 100.0 * ours.per_s() / base.per_s().max(1e-9);
    let per_round: Vec<f64> = ours
        .round_rates
        .iter()
        .zip(&base.round_rates)
        .map(|(o, b)| 100.0 * o / b.max(1e-9))
        .collect();
    let lo = per_round.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = per_round.iter().copied().fold(0.0, f64::max);
    let cpu = match (ours.cpu_us(), base.cpu_us()) {
        (Some(o), Some(b)) => format!(
            "; CPU per request {o:.1} us vs {b:.1} us (baseline's is {:.0}% of ours)",
            100.0 * b / o.max(1e-9)
        ),
        _ => String::new(),
    };
    println!(
        "{name}: {} vs baseline {}: {ratio:.0}% of baseline throughput (single rounds {lo:.0}-{hi:.0}%){cpu}",
        ours.describe(),
        base.describe(),
    );
}

fn telemetry_rows(n: usize) -> Vec<TelemetryRow> {
    (0..n)
        .map(|k| TelemetryRow {
            tick: k as i64,
            robot_time_s: k as f64 * 0.02,
            phase: "steady_transport".into(),
            stage: Some("steady_transport".into()),
            rod_lengths_m: [0.48, 0.52, 0.48, 0.52],
            rod_forces_n: [600.0, -90.0, 500.0, -90.0],
            axes: StoredAxes {
                chassis_m: 1.0,
                slewing_deg: 0.0,
                slide_m: 0.08,
                lift_m: 0.2,
            },
            body_angle_deg: 17.5,
            pressure_peak_kpa: 22.0,
            pressure_mean_kpa: 10.0,
        })
        .collect()
}

async fn telemetry_ingestion(dir: &std::path::Path) {
    let rows = telemetry_rows(100_000);
    let batch = ((nursebot_server::robot::TELEMETRY_BATCH_S
        * nursebot_server::robot::TELEMETRY_STORE_HZ) as usize)
        .max(1)
        * 50;
    let db = Db::open(&dir.join("ingest.db")).await.expect("db");
    let patient = db
        .insert_patient(&nursebot_server::records::NewPatient {
            ward_code: nursebot_server::records::WardCode::parse("BENCH").expect("a ward code"),
            height_mm: 1700.0,
            weight_kg: 70.0,
        })
        .await
        .expect("patient");
    let transfer = db
        .create_transfer(
            patient.id,
            ("chair", 450.0),
            ("bed", 550.0),
            2.0,
            100.0,
            None,
        )
        .await
        .expect("transfer");
    let t = Instant::now();
    for chunk in rows.chunks(batch) {
        db.insert_telemetry(transfer, chunk).await.expect("insert");
    }
    let ours = rows.len() as f64 / t.elapsed().as_secs_f64();
    db.close().await;

    // Raw: the same rows, one prepared multi-value statement per batch, in one transaction each.
    let raw = sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(
            sqlx::sqlite::SqliteConnectOptions::new()
                .filename(dir.join("raw.db"))
                .create_if_missing(true)
                .journal_mode(sqlx::sqlite::SqliteJournalMode::Wal)
                .synchronous(sqlx::sqlite::SqliteSynchronous::Normal),
        )
        .await
        .expect("raw db");
    sqlx::query("CREATE TABLE t (a INTEGER, b INTEGER, c REAL, d TEXT, e TEXT, f1 REAL, f2 REAL, f3 REAL, f4 REAL, g1 REAL, g2 REAL, g3 REAL, g4 REAL, h1 REAL, h2 REAL, h3 REAL, h4 REAL, i REAL, j REAL, k REAL)").execute(&raw).await.expect("table");
    let t = Instant::now();
    for chunk in rows.chunks(batch) {
        let mut tx = raw.begin().await.expect("tx");
        for r in chunk {
            sqlx::query(
                "INSERT INTO t VALUES (1, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(r.tick)
            .bind(r.robot_time_s)
            .bind(&r.phase)
            .bind(&r.stage)
            .bind(r.rod_lengths_m[0])
            .bind(r.rod_lengths_m[1])
            .bind(r.rod_lengths_m[2])
            .bind(r.rod_lengths_m[3])
            .bind(r.rod_forces_n[0])
            .bind(r.rod_forces_n[1])
            .bind(r.rod_forces_n[2])
            .bind(r.rod_forces_n[3])
            .bind(r.axes.chassis_m)
            .bind(r.axes.slewing_deg)
            .bind(r.axes.slide_m)
            .bind(r.axes.lift_m)
            .bind(r.body_angle_deg)
            .bind(r.pressure_peak_kpa)
            .bind(r.pressure_mean_kpa)
            .execute(&mut *tx)
            .await
            .expect("insert");
        }
        tx.commit().await.expect("commit");
    }
    let base = rows.len() as f64 / t.elapsed().as_secs_f64();
    println!(
        "telemetry ingestion: {ours:.0} rows/s through Db::insert_telemetry vs {base:.0} rows/s raw batched inserts ({:.0}%), batches of {batch}",
        100.0 * ours / base
    );
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    // The server's own log subscriber (`nursebot serve`'s: `RUST_LOG`, else `info`, to stderr).
    // Without one, tracing's `log` compatibility visits every span the stack creates
    // (`Span::record_all`, `Span::log` in the profile), which a running server, whose subscriber
    // turns a disabled call site off once, never does.
    nursebot_server::cli::install_log_subscriber();
    let dir = std::env::temp_dir().join(format!("nursebot-api-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut robot = RobotParams::shipped();
    // Overrides for comparing loop settings under load.
    if let Some(spin) = std::env::var("NURSEBOT_BENCH_SPIN_US")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        robot.control.spin_us = spin;
    }
    if let Some(p) = std::env::var("NURSEBOT_BENCH_PRIORITY")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        robot.control.realtime_priority = p;
    }
    println!(
        "control loop: spin_us {}, realtime_priority {}",
        robot.control.spin_us, robot.control.realtime_priority
    );
    let config = ServeConfig {
        robot: RobotConfig {
            mechanism: MechanismParams::shipped(),
            robot,
            seed: 1,
            hardware: robot_core::hardware::file::HardwareFile::all_simulated(),
        },
        http: "127.0.0.1:0".parse()?,
        grpc: "127.0.0.1:0".parse()?,
        db: dir.join("nursebot.db"),
        tls: None,
        insecure_http: false,
    };
    let app = Application::build(config).await?;
    let (http, grpc) = (app.http_addr()?, app.grpc_addr()?);
    let state = app.state().clone();
    let token = state.auth.create("bench", Role::Admin).await?;
    let patient = state
        .robot
        .db()
        .insert_patient(&nursebot_server::records::NewPatient {
            ward_code: nursebot_server::records::WardCode::parse("BENCH").expect("a ward code"),
            height_mm: 1700.0,
            weight_kg: 70.0,
        })
        .await?;
    let transfer = state
        .robot
        .db()
        .create_transfer(
            patient.id,
            ("chair", 450.0),
            ("bed", 550.0),
            2.0,
            100.0,
            None,
        )
        .await?;
    // Staff review finished transfers.
    state.robot.db().set_outcome(transfer, "completed").await?;
    tokio::spawn(app.run_until(std::future::pending()));

    // Baselines: an axum hello-world returning the same bytes, and a bare tonic server.
    let body = axum::body::Bytes::from(summary_body(&state, transfer).await);
    let hello = axum::Router::new()
        .route(
            "/hello",
            axum::routing::get(move || {
                // The same answer on the wire: the body and the headers every `/api/` answer
                // carries (`rest::edge`'s), the cheapest way axum can send them.
                use axum::http::header::{CACHE_CONTROL, CONTENT_TYPE, X_CONTENT_TYPE_OPTIONS};
                let headers = [
                    (CONTENT_TYPE, "application/json"),
                    (CACHE_CONTROL, "no-store"),
                    (X_CONTENT_TYPE_OPTIONS, "nosniff"),
                ];
                std::future::ready((headers, body.clone()))
            }),
        )
        .route("/ok", axum::routing::get(|| std::future::ready("ok")));
    // Each baseline is served through the server's own transport: the same guarded listener
    // (connection cap, head and idle timeouts), TCP_NODELAY where the server sets it (gRPC: yes;
    // REST: the server's `tap_io` sets nothing, so neither does the baseline) and the same
    // stream limit, so the difference measured is the handlers' and their layers', not the
    // sockets'. The gRPC baseline keeps the server's HTTP/2 keep-alive too: its ping fires
    // every 10 s, but with it on every frame received is noted (a lock and a clock read).
    let hello_listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let hello_addr = hello_listener.local_addr()?;
    let hello_listener =
        GuardedListener::new(hello_listener, Protocol::Http1, Limits::default()).tap_io(|_| {});
    let served = hello.clone();
    tokio::spawn(async move {
        axum::serve(
            hello_listener,
            served.into_make_service_with_connect_info::<SocketAddr>(),
        )
        .await
    });

    let detail = format!("/api/v1/transfers/{transfer}");
    if let Some(n) = std::env::var("NURSEBOT_BENCH_ONESHOT")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        let ours = nursebot_server::rest::router(state.clone());
        oneshot_phase(&ours, &hello, &detail, &token, n).await;
        let _ = std::fs::remove_dir_all(&dir);
        return Ok(());
    }
    let before = state.robot.counters().stats();
    println!(
        "each comparison: {} rounds a side, {} s a side in all, {} clients, load average {}",
        std::env::var("NURSEBOT_BENCH_ROUNDS").unwrap_or_else(|_| "5".into()),
        seconds(),
        connections(),
        load_average()
    );
    let comparisons = [
        (
            &*detail,
            "/hello",
            "the same bytes",
            "REST GET /api/v1/transfers/{id}",
        ),
        // Where the difference goes: every layer without auth or a handler (two bytes) against
        // a hello-world of the same two bytes; the rest of the gap above is the token and role
        // check and the handler.
        (
            "/healthz",
            "/ok",
            "2 B",
            "REST GET /healthz (every layer, no auth)",
        ),
    ];
    for (ours, hello, bytes, name) in comparisons {
        let sides = [
            http_side(http, ours, &token),
            http_side(hello_addr, hello, &token),
        ];
        if let [ours, base] = &mut rounds(&sides).await[..] {
            print(&format!("{name} vs hello-world of {bytes}"), ours, base);
        }
    }

    // gRPC: the same client, with the same token in every call's metadata, against nursebot and
    // a bare tonic server answering `GetState` with a pre-built copy of nursebot's own reply.
    let auth: tonic::metadata::MetadataValue<_> = format!("Bearer {token}").parse()?;
    let call = |channel: tonic::transport::Channel| {
        let (client, auth) = (RobotControlClient::new(channel), auth.clone());
        move || {
            let (mut c, auth) = (client.clone(), auth.clone());
            async move {
                let mut req = tonic::Request::new(GetStateRequest {});
                req.metadata_mut().insert("authorization", auth);
                c.get_state(req).await.map(tonic::Response::into_inner)
            }
        }
    };
    let ours_call = call(
        tonic::transport::Channel::from_shared(format!("http://{grpc}"))?
            .connect()
            .await?,
    );
    let reply = ours_call().await?;
    let bare_addr = bare_grpc(BareState(Arc::new(reply))).await?;
    let bare = tonic::transport::Channel::from_shared(format!("http://{bare_addr}"))?
        .connect()
        .await?;
    let bare_call = call(bare.clone());
    let health_client = tonic_health::pb::health_client::HealthClient::new(bare);
    let mut r = rounds(&[
        grpc_side(move || {
            let f = ours_call();
            async move { f.await.is_ok() }
        }),
        grpc_side(move || {
            let f = bare_call();
            async move { f.await.is_ok() }
        }),
        grpc_side(move || {
            let mut c = health_client.clone();
            async move {
                let request = tonic_health::pb::HealthCheckRequest {
                    service: String::new(),
                };
                c.check(request).await.is_ok()
            }
        }),
    ])
    .await;
    if let [ours, base, health] = &mut r[..] {
        print(
            "gRPC RobotControl/GetState vs bare GetState of the same reply",
            ours,
            base,
        );
        // What the ~30-field reply costs against a one-field one, both bare.
        print(
            "gRPC bare GetState vs bare Health/Check (the reply's size)",
            base,
            health,
        );
    }
    println!("load average after the API phases {}", load_average());
    let after = state.robot.counters().stats();
    let hist: Vec<u64> = after
        .lateness_histogram
        .iter()
        .zip(&before.lateness_histogram)
        .map(|(a, b)| a - b)
        .collect();
    let total: u64 = hist.iter().sum();
    let p99 = {
        let want = (0.99 * total as f64).ceil() as u64;
        let mut seen = 0;
        hist.iter()
            .position(|c| {
                seen += c;
                seen >= want
            })
            .map_or(0, |i| {
                (i as u64 + 1) * robot_core::control::LATENESS_BUCKET_NS / 1000
            })
    };
    println!(
        "control loop under that load: {} ticks, p99 lateness {p99} us, {} deadline misses, {} telemetry dropped",
        total,
        after.deadline_misses - before.deadline_misses,
        after.telemetry_dropped - before.telemetry_dropped
    );
    telemetry_ingestion(&dir).await;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// The request path in process (`NURSEBOT_BENCH_ONESHOT=<n>`, instead of the phases above): `n`
/// `GET /api/v1/transfers/{id}` through the server's own router (`rest::router`: the edge, the
/// token and role check, the handler, the cached body) against `n` through the hello-world's
/// router, called as hyper calls them (`oneshot` on a clone, the peer's address in the
/// extensions) and each answer's body read, without sockets, hyper or the kernel. What it is for:
/// counting instructions, which a busy machine does not change, e.g.
/// `valgrind --tool=callgrind --collect-atstart=no --toggle-collect='api::measured_*'` on the bench
/// binary, then `callgrind_annotate --inclusive=yes` for `api::measured_ours` and
/// `api::measured_hello`. It prints the time per request too.
async fn oneshot_phase(
    ours: &axum::Router,
    hello: &axum::Router,
    detail: &str,
    token: &str,
    n: usize,
) {
    use tower::ServiceExt as _;
    // Small chunks, each after a warm-up call: under valgrind a chunk stays within
    // `auth::CACHE_TTL`, so every counted request finds its token checked, as in the bench.
    const CHUNK: usize = 100;
    let request = |path: &str| {
        let mut r = axum::http::Request::get(path)
            .header(axum::http::header::HOST, "127.0.0.1")
            .header(axum::http::header::AUTHORIZATION, format!("Bearer {token}"))
            .body(axum::body::Body::empty())
            .expect("a request");
        let peer = SocketAddr::from(([127, 0, 0, 1], 40000));
        r.extensions_mut().insert(axum::extract::ConnectInfo(peer));
        r
    };
    let (mut ours_s, mut hello_s, mut done, mut ok) = (0.0, 0.0, 0, 0);
    while done < n {
        let k = CHUNK.min(n - done);
        for (router, path) in [(ours, detail), (hello, "/hello")] {
            let _ = router.clone().oneshot(request(path)).await;
        }
        let batch: Vec<_> = (0..k).map(|_| request(detail)).collect();
        let t = Instant::now();
        ok += measured_ours(ours, batch);
        ours_s += t.elapsed().as_secs_f64();
        let batch: Vec<_> = (0..k).map(|_| request("/hello")).collect();
        let t = Instant::now();
        ok += measured_hello(hello, batch);
        hello_s += t.elapsed().as_secs_f64();
        done += k;
    }
    let us = |s: f64| 1e6 * s / n.max(1) as f64;
    println!(
        "in process, {n} requests a side ({ok} of {} answered 200): GET {detail} {:.2} us a request, hello-world {:.2} us",
        2 * n,
        us(ours_s),
        us(hello_s)
    );
}

/// The server's side of [`oneshot_phase`] (a function of its own for callgrind's inclusive cost).
#[inline(never)]
fn measured_ours(router: &axum::Router, requests: Vec<axum::extract::Request>) -> usize {
    // Not the same code as the other side's, so the compiler cannot merge the two.
    std::hint::black_box("ours");
    drive(router, requests)
}

/// The hello-world's side of [`oneshot_phase`].
#[inline(never)]
fn measured_hello(router: &axum::Router, requests: Vec<axum::extract::Request>) -> usize {
    // Not the same code as the other side's, so the compiler cannot merge the two.
    std::hint::black_box("hello");
    drive(router, requests)
}

/// Answers each request through `router` and reads its body, polling in place (a cached answer
/// is ready at once; anything else is polled again until it is); returns how many were 200.
#[inline(always)]
fn drive(router: &axum::Router, requests: Vec<axum::extract::Request>) -> usize {
    use http_body_util::BodyExt as _;
    use std::task::Poll;
    use tower::ServiceExt as _;
    let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
    let mut ok = 0;
    for request in requests {
        let mut answer = std::pin::pin!(async {
            let response = router.clone().oneshot(request).await.ok()?;
            let status = response.status();
            response.into_body().collect().await.ok()?;
            Some(status)
        });
        let status = loop {
            if let Poll::Ready(status) = answer.as_mut().poll(&mut cx) {
                break status;
            }
            std::thread::yield_now();
        };
        ok += usize::from(status == Some(axum::http::StatusCode::OK));
    }
    ok
}

/// The transfer summary's JSON, fetched once, for the hello-world to return the same bytes.
async fn summary_body(state: &nursebot_server::app::AppState, transfer: i64) -> String {
    nursebot_server::records::transfer_detail(&state.robot, transfer)
        .await
        .ok()
        .and_then(|v| serde_json::to_string(&v).ok())
        .unwrap_or_default()
}

/// The load average (1, 5 and 15 min), as /proc/loadavg says.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

/// The gRPC baseline: `RobotControl/GetState` answered with a pre-built copy of the server's own
/// reply, by hand as tonic's generated server does it (the same codec, a boxed future for the
/// method and one for the call), without nursebot's authentication, role check, metrics,
/// layers or state build.
#[derive(Clone)]
struct BareState(Arc<RobotState>);

impl tonic::server::NamedService for BareState {
    const NAME: &'static str = "nursebot.v1.RobotControl";
}

impl tonic::server::UnaryService<GetStateRequest> for BareState {
    type Response = RobotState;
    type Future = tonic::codegen::BoxFuture<tonic::Response<RobotState>, tonic::Status>;

    fn call(&mut self, _: tonic::Request<GetStateRequest>) -> Self::Future {
        let reply = self.0.clone();
        Box::pin(async move { Ok(tonic::Response::new(RobotState::clone(&reply))) })
    }
}

impl<B> tower::Service<tonic::codegen::http::Request<B>> for BareState
where
    B: tonic::codegen::Body + Send + 'static,
    B::Error: Into<tonic::codegen::StdError> + Send + 'static,
{
    type Response = tonic::codegen::http::Response<tonic::body::Body>;
    type Error = std::convert::Infallible;
    type Future = tonic::codegen::BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(
        &mut self,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Result<(), Self::Error>> {
        std::task::Poll::Ready(Ok(()))
    }

    fn call(&mut self, req: tonic::codegen::http::Request<B>) -> Self::Future {
        let method = self.clone();
        Box::pin(async move {
            if req.uri().path() != "/nursebot.v1.RobotControl/GetState" {
                return Ok(tonic::Status::unimplemented("only GetState").into_http());
            }
            let mut grpc = tonic::server::Grpc::new(tonic_prost::ProstCodec::default());
            Ok(grpc.unary(method, req).await)
        })
    }
}

/// Serves the bare GetState and a health service on the server's gRPC transport settings (the
/// guarded listener, TCP_NODELAY, the keep-alive, the stream limit); returns its address.
async fn bare_grpc(state: BareState) -> std::io::Result<SocketAddr> {
    let (_reporter, health) = tonic_health::server::health_reporter();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let incoming =
        GuardedListener::new(listener, Protocol::Http2, Limits::default()).into_stream(true);
    tokio::spawn(
        tonic::transport::Server::builder()
            .http2_keepalive_interval(Some(nursebot_server::grpc::KEEPALIVE_INTERVAL))
            .http2_keepalive_timeout(Some(nursebot_server::grpc::KEEPALIVE_TIMEOUT))
            .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION))
            .add_service(health)
            .add_service(state)
            .serve_with_incoming(incoming),
    );
    Ok(addr)
}
