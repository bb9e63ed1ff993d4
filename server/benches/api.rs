//! API benchmarks (a bench binary; `cargo bench -p nursebot-server --bench api`), measured side by
//! side in one run on this machine:
//!
//! 1. REST `GET /api/v1/transfers/{id}` against an axum hello-world returning JSON of the same size;
//! 2. gRPC `RobotControl/GetState` against a bare tonic server's `grpc.health.v1.Health/Check`;
//! 3. telemetry ingestion through the server's recorder path (`Db::insert_telemetry`, batches of
//!    one batch interval) against raw batched inserts of the same rows;
//! 4. the control loop's tick lateness and deadline misses while 1 and 2 load the API;
//! 5. where 1 loses, layer by layer: `/healthz` (every middleware layer, no auth) and
//!    `/api/v1/robot/limits` (the token and role check) against a hello-world of two bytes.
//!
//! Each baseline is served through the server's own transport (its guarded listener and socket
//! settings) and every HTTP request goes through the same hyper client.
//!
//! `NURSEBOT_BENCH_SECONDS` sets each load phase's length (default 5); `NURSEBOT_BENCH_CONNECTIONS`
//! the concurrent clients (default 16); `NURSEBOT_BENCH_SPIN_US` and `NURSEBOT_BENCH_PRIORITY`
//! override the robot file's `control.spin_us` and `control.realtime_priority`.

use axum::serve::ListenerExt as _;
use nursebot_server::app::{Application, ServeConfig};
use nursebot_server::auth::Role;
use nursebot_server::connections::{GuardedListener, Limits, MAX_STREAMS_PER_CONNECTION, Protocol};
use nursebot_server::db::{Db, StoredAxes, TelemetryRow};
use nursebot_server::proto::GetStateRequest;
use nursebot_server::proto::robot_control_client::RobotControlClient;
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

/// Throughput and latency percentiles of a load phase.
struct Load {
    requests: u64,
    errors: u64,
    per_s: f64,
    p50_us: f64,
    p99_us: f64,
}

fn summarise(mut latencies: Vec<Duration>, errors: u64, elapsed: f64) -> Load {
    latencies.sort();
    let pct = |p: f64| {
        latencies
            .get(((latencies.len() as f64 * p) as usize).min(latencies.len().saturating_sub(1)))
            .map_or(0.0, |d| d.as_secs_f64() * 1e6)
    };
    Load {
        requests: latencies.len() as u64,
        errors,
        per_s: latencies.len() as f64 / elapsed,
        p50_us: pct(0.50),
        p99_us: pct(0.99),
    }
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

async fn http_load(addr: SocketAddr, path: &str, token: &str) -> Load {
    let stop = Arc::new(AtomicBool::new(false));
    let started = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..connections() {
        let (stop, path, token) = (stop.clone(), path.to_string(), token.to_string());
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
    tokio::time::sleep(Duration::from_secs_f64(seconds())).await;
    stop.store(true, Ordering::Relaxed);
    let mut all = Vec::new();
    let mut errors = 0;
    for t in tasks {
        if let Ok((l, e)) = t.await {
            all.extend(l);
            errors += e;
        }
    }
    summarise(all, errors, started.elapsed().as_secs_f64())
}

/// Runs `call` from many concurrent tasks for the phase's length.
async fn grpc_load<F, Fut>(call: F) -> Load
where
    F: Fn() -> Fut + Send + Sync + 'static + Clone,
    Fut: std::future::Future<Output = bool> + Send,
{
    let stop = Arc::new(AtomicBool::new(false));
    let started = Instant::now();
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
    tokio::time::sleep(Duration::from_secs_f64(seconds())).await;
    stop.store(true, Ordering::Relaxed);
    let mut all = Vec::new();
    let mut errors = 0;
    for t in tasks {
        if let Ok((l, e)) = t.await {
            all.extend(l);
            errors += e;
        }
    }
    summarise(all, errors, started.elapsed().as_secs_f64())
}

fn print(name: &str, ours: &Load, base: &Load) {
    println!(
        "{name}: {:.0} req/s (p50 {:.0} us, p99 {:.0} us, {} errors) vs baseline {:.0} req/s (p50 {:.0} us, p99 {:.0} us): {:.0}% of baseline throughput",
        ours.per_s,
        ours.p50_us,
        ours.p99_us,
        ours.errors,
        base.per_s,
        base.p50_us,
        base.p99_us,
        100.0 * ours.per_s / base.per_s.max(1e-9)
    );
    let _ = ours.requests;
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

    // Baselines: an axum hello-world returning JSON of the same size, and a bare tonic server.
    let body = summary_body(&state, transfer).await;
    let hello = axum::Router::new()
        .route(
            "/hello",
            axum::routing::get(move || {
                std::future::ready(([("content-type", "application/json")], body.clone()))
            }),
        )
        .route("/ok", axum::routing::get(|| std::future::ready("ok")));
    // Each baseline is served through the server's own transport: the same guarded listener
    // (connection cap, head and idle timeouts), TCP_NODELAY where the server sets it (gRPC: yes;
    // REST: the server's `tap_io` sets nothing, so neither does the baseline) and the same
    // stream limit, so the difference measured is the handlers' and their layers', not the
    // sockets'. (The server's HTTP/2 keep-alive pings every 10 s, outside a 5 s phase.)
    let hello_listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let hello_addr = hello_listener.local_addr()?;
    let hello_listener =
        GuardedListener::new(hello_listener, Protocol::Http1, Limits::default()).tap_io(|_| {});
    tokio::spawn(async move {
        axum::serve(
            hello_listener,
            hello.into_make_service_with_connect_info::<SocketAddr>(),
        )
        .await
    });
    let (_reporter, health) = tonic_health::server::health_reporter();
    let bare_listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let bare_addr = bare_listener.local_addr()?;
    let bare_incoming =
        GuardedListener::new(bare_listener, Protocol::Http2, Limits::default()).into_stream(true);
    tokio::spawn(
        tonic::transport::Server::builder()
            .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION))
            .add_service(health)
            .serve_with_incoming(bare_incoming),
    );

    let before = state.robot.counters().stats();
    let ours = http_load(http, &format!("/api/v1/transfers/{transfer}"), &token).await;
    let base = http_load(hello_addr, "/hello", &token).await;
    print("REST GET /api/v1/transfers/{id}", &ours, &base);
    // Where the difference goes, layer by layer (docs/PERFORMANCE.md): every middleware layer
    // without auth or a handler (`/healthz`, two bytes) against a hello-world of the same two
    // bytes; then a small authenticated route (token, role check, a few hundred bytes).
    let layers = http_load(http, "/healthz", &token).await;
    let small = http_load(hello_addr, "/ok", &token).await;
    print("REST GET /healthz (every layer, no auth)", &layers, &small);
    let authed = http_load(http, "/api/v1/robot/limits", &token).await;
    print(
        "REST GET /api/v1/robot/limits (auth and role check)",
        &authed,
        &small,
    );

    let channel = tonic::transport::Channel::from_shared(format!("http://{grpc}"))?
        .connect()
        .await?;
    let auth: tonic::metadata::MetadataValue<_> = format!("Bearer {token}").parse()?;
    let client = RobotControlClient::new(channel);
    let ours = grpc_load(move || {
        let mut c = client.clone();
        let auth = auth.clone();
        async move {
            let mut req = tonic::Request::new(GetStateRequest {});
            req.metadata_mut().insert("authorization", auth);
            c.get_state(req).await.is_ok()
        }
    })
    .await;
    let bare = tonic::transport::Channel::from_shared(format!("http://{bare_addr}"))?
        .connect()
        .await?;
    let health_client = tonic_health::pb::health_client::HealthClient::new(bare);
    let base = grpc_load(move || {
        let mut c = health_client.clone();
        async move {
            c.check(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await
            .is_ok()
        }
    })
    .await;
    print("gRPC RobotControl/GetState", &ours, &base);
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
                (i as u64 + 1) * robot_core::control::LATENESS_BUCKET_US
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

/// The transfer summary's JSON, fetched once, for the hello-world to return the same bytes.
async fn summary_body(state: &nursebot_server::app::AppState, transfer: i64) -> String {
    nursebot_server::records::transfer_detail(&state.robot, transfer)
        .await
        .ok()
        .and_then(|v| serde_json::to_string(&v).ok())
        .unwrap_or_default()
}
