//! What a hostile user on the ward network can and cannot do, end to end against the real
//! `nursebot serve` (issue 11's numbered defects, each with the test that shows it fixed):
//! someone else's token guesses never lock a valid token out of the emergency stop; a lease id is
//! useless to anyone but the token that took it; an abandoned start moves nothing, starts go
//! before queued plans and plans are capped per user; revoked tokens lose their streams; slow and
//! silent connections are closed while real requests are served; free text stays out of the log;
//! a heartbeat lapse the loop catches is audited; API answers are not cached; date filters are
//! instants; gRPC input errors are bounded and INVALID_ARGUMENT; reflection answers v1alpha.

use nursebot_server::db::Db;
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_server::proto::telemetry_client::TelemetryClient;
use nursebot_server::proto::{
    AcquireLeaseRequest, CreatePatientRequest, EmergencyStopRequest, GetStateRequest,
    InjectFaultRequest, ListTransfersRequest, Phase, SetSpeedRequest, StartTransferRequest,
    StreamStateRequest, StreamTelemetryRequest, SurfaceKind,
};
use nursebot_tests::rest::{Client, Reply};
use nursebot_tests::rpc::{bounded, connect, lease, req, surface};
use nursebot_tests::{TestServer, wait_for};
use serde_json::{Value, json};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::Code;
use tonic::transport::Channel;

/// A generous bound on anything that should happen "soon" (the machine is shared and busy).
const SOON: Duration = Duration::from_secs(30);

// --- REST helpers --------------------------------------------------------------------------------

fn acquire(c: &Client, token: &str, body: &Value) -> Reply {
    c.post("/api/v1/robot/lease", token, body)
}

fn start_body(lease_id: &str, patient: i64) -> Value {
    json!({"lease_id": lease_id, "patient_id": patient,
           "from": {"kind": "bed"}, "to": {"kind": "wheelchair", "seat_height_mm": 480}})
}

/// Takes the lease for `token`, asserting it is granted; its id.
fn take_lease(c: &Client, token: &str) -> String {
    let r = acquire(c, token, &json!({}));
    assert_eq!(r.status, 200, "{}", r.text);
    r.json()["lease_id"].as_str().unwrap().to_string()
}

// --- gRPC helpers --------------------------------------------------------------------------------

fn start_request(lease_id: &str, patient: i64) -> StartTransferRequest {
    StartTransferRequest {
        lease_id: lease_id.to_string(),
        patient_id: patient,
        from: surface(SurfaceKind::Chair),
        to: surface(SurfaceKind::Bed),
        distance_m: None,
    }
}

async fn grpc_patient(ch: &Channel, token: &str) -> i64 {
    RecordsClient::new(ch.clone())
        .create_patient(req(
            token,
            CreatePatientRequest {
                ward_code: "W3-12".into(),
                height_mm: 1700.0,
                weight_kg: 70.0,
            },
        ))
        .await
        .expect("CreatePatient")
        .into_inner()
        .id
}

async fn phase(control: &mut RobotControlClient<Channel>, token: &str) -> Phase {
    control
        .get_state(req(token, GetStateRequest {}))
        .await
        .expect("GetState")
        .into_inner()
        .phase()
}

// --- 1. the lockout and the emergency stop -------------------------------------------------------

#[test]
fn someone_elses_guesses_never_lock_a_valid_token_out_of_the_emergency_stop() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let nurse = server.token("nurse", "nurse-ann");
    let lease_id = take_lease(&c, &nurse);
    // Someone at the same address (the ward's NAT) guesses until locked out.
    let statuses: Vec<u16> = (0..15)
        .map(|i| {
            c.get("/api/v1/robot/state", &format!("nbt_{i:064x}"))
                .status
        })
        .collect();
    assert_eq!(statuses[0], 401, "{statuses:?}");
    assert_eq!(statuses[14], 429, "{statuses:?}");
    // The nurse at that address still stops the robot and heartbeats.
    let r = c.post(
        "/api/v1/robot/heartbeat",
        &nurse,
        &json!({"lease_id": lease_id}),
    );
    assert_eq!(r.status, 200, "heartbeat: {}", r.text);
    let r = c.post(
        "/api/v1/robot/emergency-stop",
        &nurse,
        &json!({"reason": "test"}),
    );
    assert_eq!(r.status, 200, "emergency stop: {}", r.text);
    assert_eq!(r.json()["phase"], "emergency_stopped");
    // The guesser is still refused, and the lockout was logged (never the tokens tried).
    assert_eq!(c.get("/api/v1/robot/state", "nbt_more").status, 429);
    let log = server.stderr();
    assert!(log.contains("locked out"), "no lockout in the log:\n{log}");
    assert!(!log.contains("nbt_"), "a token in the log");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_grpc_a_locked_out_address_still_gets_its_valid_emergency_stop() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    bounded(async {
        let mut control = RobotControlClient::new(connect(&server).await);
        let mut codes = Vec::new();
        for k in 0..12 {
            let r = control
                .get_state(req(&format!("nbt_wrong{k}"), GetStateRequest {}))
                .await;
            codes.push(r.map(|_| ()).unwrap_err().code());
        }
        assert_eq!(codes[11], Code::ResourceExhausted, "{codes:?}");
        let stopped = control
            .emergency_stop(req(
                &nurse,
                EmergencyStopRequest {
                    reason: "test".into(),
                },
            ))
            .await
            .expect("the emergency stop with a valid token")
            .into_inner();
        assert_eq!(stopped.phase(), Phase::EmergencyStopped);
    })
    .await;
}

// --- 2. leases belong to the token that took them ------------------------------------------------

#[test]
fn a_lease_id_is_no_use_to_anyone_but_the_token_that_took_it() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let ann = server.token("nurse", "nurse-ann");
    let bo = server.token("nurse", "nurse-bo");
    let patient = c.create_patient(&ann);
    // The holder shown is the token's user, never the free text sent.
    let r = acquire(&c, &ann, &json!({"holder": "Dr. Someone Else"}));
    assert_eq!(r.status, 200, "{}", r.text);
    assert_eq!(r.json()["holder"], "nurse-ann");
    let lease_id = r.json()["lease_id"].as_str().unwrap().to_string();
    let state = c.get("/api/v1/robot/state", &bo).json();
    assert_eq!(state["lease"]["holder"], "nurse-ann");

    let r = c.post(
        "/api/v1/robot/transfers",
        &ann,
        &start_body(&lease_id, patient),
    );
    assert_eq!(r.status, 201, "{}", r.text);
    let beat = |token: &str| {
        c.post(
            "/api/v1/robot/heartbeat",
            token,
            &json!({ "lease_id": lease_id }),
        )
    };
    // Another nurse with the first nurse's lease id: refused, everything.
    for path in ["pause", "resume", "heartbeat", "abort"] {
        let r = c.post(
            &format!("/api/v1/robot/{path}"),
            &bo,
            &json!({ "lease_id": lease_id }),
        );
        assert_eq!(r.status, 409, "{path}: {}", r.text);
        assert_eq!(r.json()["error"]["code"], "no_lease", "{path}");
        assert!(
            r.text.contains("belongs to nurse-ann"),
            "{path}: {}",
            r.text
        );
    }
    let r = c.delete("/api/v1/robot/lease", &bo, &json!({ "lease_id": lease_id }));
    assert_eq!(r.status, 409, "release: {}", r.text);
    assert_eq!(beat(&ann).status, 200);
    // The same nurse taking the lease again mid-transfer is a take-over: it needs a reason.
    let r = acquire(&c, &ann, &json!({}));
    assert_eq!(r.status, 409, "{}", r.text);
    assert_eq!(r.json()["error"]["code"], "no_lease");
    let r = acquire(&c, &ann, &json!({"take_over": true}));
    assert_eq!(r.status, 400, "{}", r.text);
    assert_eq!(r.json()["error"]["field"], "reason");
    let r = acquire(
        &c,
        &ann,
        &json!({"take_over": true, "reason": "the tablet restarted"}),
    );
    assert_eq!(r.status, 200, "{}", r.text);
    let new_id = r.json()["lease_id"].as_str().unwrap().to_string();
    assert_ne!(new_id, lease_id);
    let r = c.post("/api/v1/robot/abort", &ann, &json!({ "lease_id": new_id }));
    assert_eq!(r.status, 200, "{}", r.text);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_grpc_another_users_heartbeat_or_release_with_a_lease_id_is_refused() {
    let server = TestServer::start();
    let ann = server.token("nurse", "nurse-ann");
    let bo = server.token("nurse", "nurse-bo");
    let eng = server.token("engineer", "eng-1");
    bounded(async {
        let mut control = RobotControlClient::new(connect(&server).await);
        let granted = control
            .acquire_lease(req(
                &ann,
                AcquireLeaseRequest {
                    holder: "Dr. Someone Else".into(),
                    ..Default::default()
                },
            ))
            .await
            .expect("AcquireLease")
            .into_inner();
        assert_eq!(granted.holder, "nurse-ann");
        let id = granted.lease_id;
        let beat = control.heartbeat(req(&bo, lease(&id))).await;
        assert_eq!(beat.unwrap_err().code(), Code::FailedPrecondition);
        let release = control.release_lease(req(&eng, lease(&id))).await;
        let e = release.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition);
        assert!(
            e.message().contains("belongs to nurse-ann"),
            "{}",
            e.message()
        );
        let pause = control.pause(req(&bo, lease(&id))).await;
        assert_eq!(pause.unwrap_err().code(), Code::FailedPrecondition);
        control
            .heartbeat(req(&ann, lease(&id)))
            .await
            .expect("the holder's own heartbeat");
        control
            .release_lease(req(&ann, lease(&id)))
            .await
            .expect("the holder's own release");
    })
    .await;
}

// --- 3. abandoned starts, priority over plans, plans capped per user -----------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_start_past_its_callers_deadline_does_not_move_the_robot() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    bounded(async {
        let ch = connect(&server).await;
        let mut control = RobotControlClient::new(ch.clone());
        let patient = grpc_patient(&ch, &nurse).await;
        let id = control
            .acquire_lease(req(&nurse, AcquireLeaseRequest::default()))
            .await
            .expect("AcquireLease")
            .into_inner()
            .lease_id;
        // The caller gives 1 ms: far less than a plan takes, so it has gone before the robot
        // could move.
        let mut hurried = req(&nurse, start_request(&id, patient));
        hurried.set_timeout(Duration::from_millis(1));
        let r = control.start_transfer(hurried).await;
        let code = r.map(|_| ()).unwrap_err().code();
        // The client itself gives up at its deadline (tonic says CANCELLED or DEADLINE_EXCEEDED).
        assert!(
            matches!(code, Code::DeadlineExceeded | Code::Cancelled),
            "{code:?}"
        );
        // A start given time goes through: the one before it (which runs to its end first, one
        // start at a time) moved nothing and created no transfer.
        let started = control
            .start_transfer(req(&nurse, start_request(&id, patient)))
            .await
            .expect("a start with time to spare")
            .into_inner();
        assert_eq!(started.phase(), Phase::Approach);
        let listed = RecordsClient::new(ch.clone())
            .list_transfers(req(&nurse, ListTransfersRequest::default()))
            .await
            .expect("ListTransfers")
            .into_inner();
        assert_eq!(listed.total, 1, "{listed:?}");
        let _ = control
            .emergency_stop(req(&nurse, EmergencyStopRequest::default()))
            .await;
    })
    .await;
}

#[test]
fn plans_over_a_users_cap_are_refused_naming_it_and_a_start_still_goes_through() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let nurse = server.token("nurse", "nurse-ann");
    let reviewer = server.token("reviewer", "reviewer-1");
    let patient = c.create_patient(&nurse);
    let lease_id = take_lease(&c, &nurse);
    let plan = json!({"height_mm": 1650, "weight_kg": 62, "from": {"kind": "bed"},
                      "to": {"kind": "wheelchair", "seat_height_mm": 480}});
    let per_user = nursebot_server::robot::PLANS_PER_USER;
    // A burst of plans from one reviewer, all sent at once: one plans at a time, at most
    // `per_user` of them wait, the rest are refused at once.
    let burst = 6 * per_user;
    let gate = Arc::new(std::sync::Barrier::new(burst + 1));
    let threads: Vec<_> = (0..burst)
        .map(|_| {
            let (c, token, plan, gate) = (c.clone(), reviewer.clone(), plan.clone(), gate.clone());
            std::thread::spawn(move || {
                gate.wait();
                c.post("/api/v1/robot/plan", &token, &plan)
            })
        })
        .collect();
    gate.wait();
    // A nurse's start meanwhile does not wait its turn behind them.
    let r = c.post(
        "/api/v1/robot/transfers",
        &nurse,
        &start_body(&lease_id, patient),
    );
    assert_eq!(r.status, 201, "{}", r.text);
    let answers: Vec<Reply> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    let refused: Vec<&Reply> = answers.iter().filter(|r| r.status == 429).collect();
    assert!(
        answers.iter().all(|r| r.status == 200 || r.status == 429),
        "{:?}",
        answers.iter().map(|r| r.status).collect::<Vec<_>>()
    );
    assert!(
        !refused.is_empty(),
        "no plan of {burst} sent at once was refused"
    );
    for r in refused {
        assert_eq!(r.json()["error"]["code"], "too_many_plans");
        assert!(
            r.text.contains(&format!("at most {per_user} plans")),
            "{}",
            r.text
        );
    }
    let _ = c.post("/api/v1/robot/emergency-stop", &nurse, &json!({}));
}

/// Plans queued by reviewers (each up to their cap, one planned at a time) do not hold up a
/// nurse's start: when the start is answered and the robot has moved off idle, most of the plans
/// that were waiting when it was sent are still waiting. Ordering, not timing: had the start
/// queued behind them, every one would have been answered first.
#[test]
fn a_nurses_start_goes_before_plans_queued_by_reviewers() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let server = TestServer::start();
    let c = Client::new(&server);
    let nurse = server.token("nurse", "nurse-ann");
    let patient = c.create_patient(&nurse);
    let lease_id = take_lease(&c, &nurse);
    let plan = json!({"height_mm": 1650, "weight_kg": 62, "from": {"kind": "bed"},
                      "to": {"kind": "wheelchair", "seat_height_mm": 480}});
    let per_user = nursebot_server::robot::PLANS_PER_USER;
    let reviewers: Vec<String> = (0..3)
        .map(|k| server.token("reviewer", &format!("queue-reviewer-{k}")))
        .collect();
    let total = reviewers.len() * per_user;
    let answered = Arc::new(AtomicUsize::new(0));
    let (first, first_answer) = std::sync::mpsc::channel();
    let threads: Vec<_> = reviewers
        .iter()
        .flat_map(|token| std::iter::repeat_n(token.clone(), per_user))
        .map(|token| {
            let (c, plan, answered, first) =
                (c.clone(), plan.clone(), answered.clone(), first.clone());
            std::thread::spawn(move || {
                let r = c.post("/api/v1/robot/plan", &token, &plan);
                answered.fetch_add(1, Ordering::SeqCst);
                let _ = first.send(());
                r
            })
        })
        .collect();
    // Once the first plan is answered, the others (sent with it, each reviewer within their
    // cap) are waiting their turn.
    first_answer
        .recv_timeout(SOON)
        .expect("a first plan answered");
    let waiting = total - answered.load(Ordering::SeqCst);
    let r = c.post(
        "/api/v1/robot/transfers",
        &nurse,
        &start_body(&lease_id, patient),
    );
    let answered_by_start = answered.load(Ordering::SeqCst);
    assert_eq!(r.status, 201, "{}", r.text);
    let moving = c.get("/api/v1/robot/state", &nurse).json()["phase"].clone();
    assert_ne!(moving, "idle", "the start moved the robot");
    let still_waiting = total - answered_by_start;
    assert!(
        2 * still_waiting >= waiting,
        "the start waited behind the plans: {} of the {waiting} plans waiting when it was sent \
         were answered before it",
        waiting - still_waiting
    );
    for t in threads {
        let r = t.join().unwrap();
        assert_eq!(r.status, 200, "a plan within the cap: {}", r.text);
    }
    let _ = c.post("/api/v1/robot/emergency-stop", &nurse, &json!({}));
}

// --- 4. revoked tokens lose their streams --------------------------------------------------------

#[test]
fn a_revoked_token_loses_its_event_stream() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-to-revoke");
    let mut s = TcpStream::connect(server.http).unwrap();
    s.set_read_timeout(Some(SOON)).unwrap();
    write!(
        s,
        "GET /api/v1/robot/events HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {nurse}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut first = [0u8; 64];
    let n = s.read(&mut first).unwrap();
    assert!(
        String::from_utf8_lossy(&first[..n]).starts_with("HTTP/1.1 200"),
        "{}",
        String::from_utf8_lossy(&first[..n])
    );
    server.revoke("nurse-to-revoke");
    // The stream ends (the server closes it) instead of streaming on. A stream that goes on
    // sending never times out a read, so the whole wait is bounded too: the test fails with a
    // message instead of hanging.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut rest = Vec::new();
        let _ = tx.send(s.read_to_end(&mut rest).map(|_| rest.len()));
    });
    let ended = rx.recv_timeout(SOON).unwrap_or_else(|_| {
        panic!(
            "the event stream was still open {SOON:?} after the revocation (it should end within {:?})",
            nursebot_server::auth::CACHE_TTL
        )
    });
    assert!(
        ended.is_ok(),
        "the stream failed instead of ending after the revocation: {ended:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_token_loses_its_grpc_telemetry_and_state_streams() {
    let server = TestServer::start();
    let eng = server.token("engineer", "eng-to-revoke");
    bounded(async {
        let ch = connect(&server).await;
        let mut telemetry = TelemetryClient::new(ch.clone())
            .stream_telemetry(req(&eng, StreamTelemetryRequest::default()))
            .await
            .expect("StreamTelemetry")
            .into_inner();
        let mut states = RobotControlClient::new(ch.clone())
            .stream_state(req(&eng, StreamStateRequest::default()))
            .await
            .expect("StreamState")
            .into_inner();
        assert!(telemetry.message().await.expect("a sample").is_some());
        assert!(states.message().await.expect("a state").is_some());
        tokio::task::spawn_blocking({
            let server_db = server.db.clone();
            let id = server.user_id("eng-to-revoke");
            move || {
                let db = server_db.to_str().unwrap().to_string();
                let out = nursebot_tests::run(&["token", "revoke", &id, "--db", &db], "");
                assert!(out.status.success(), "{out:?}");
            }
        })
        .await
        .unwrap();
        // Both streams end with UNAUTHENTICATED (within the revocation interval; the bound
        // here is only the test's).
        for (name, end) in [
            (
                "telemetry",
                async {
                    loop {
                        match telemetry.message().await {
                            Ok(Some(_)) => continue,
                            other => return other.map(|_| ()),
                        }
                    }
                }
                .await,
            ),
            (
                "state",
                async {
                    loop {
                        match states.message().await {
                            Ok(Some(_)) => continue,
                            other => return other.map(|_| ()),
                        }
                    }
                }
                .await,
            ),
        ] {
            let e = end.expect_err(name);
            assert_eq!(e.code(), Code::Unauthenticated, "{name}: {e}");
            assert!(e.message().contains("revoked"), "{name}: {}", e.message());
        }
    })
    .await;
}

// --- 5. slow and silent connections --------------------------------------------------------------

/// Reads until the peer closes (or resets) the connection; `false` if it is still open after
/// [`SOON`] plus the limits.
fn closed_by_server(mut s: TcpStream) -> bool {
    s.set_read_timeout(Some(SOON + nursebot_server::connections::IDLE_TIMEOUT))
        .unwrap();
    let mut buf = [0u8; 1024];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => continue,
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => return true,
            Err(_) => return false,
        }
    }
}

/// Sends `bytes` one a second from its own thread until the server closes the connection;
/// the result says whether it did before all were sent.
fn trickle(mut s: TcpStream, bytes: &'static [u8]) -> std::thread::JoinHandle<bool> {
    std::thread::spawn(move || {
        for b in bytes {
            if s.write_all(&[*b]).is_err() {
                return true;
            }
            // A slow client on the wall clock is the behaviour under test (the server's
            // request-head timeout must elapse), not a wait for something to happen.
            std::thread::sleep(Duration::from_secs(1));
        }
        false
    })
}

#[test]
fn slow_and_silent_rest_connections_are_closed_while_requests_are_served() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let silent = TcpStream::connect(server.http).unwrap();
    // A request head that would take two minutes to arrive.
    let slow = trickle(
        TcpStream::connect(server.http).unwrap(),
        b"GET /api/v1/robot/state HTTP/1.1\r\nHost: slow\r\nX-Padding: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa\r\n\r\n",
    );
    // A real request is served while both are held.
    let r = c.get("/api/v1/robot/state", &server.admin_token);
    assert_eq!(r.status, 200, "{}", r.text);
    assert!(
        closed_by_server(silent),
        "the silent connection stayed open"
    );
    assert!(slow.join().unwrap(), "the trickling connection stayed open");
    let r = c.get("/api/v1/robot/state", &server.admin_token);
    assert_eq!(r.status, 200, "{}", r.text);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_and_silent_grpc_connections_are_closed_while_calls_are_served() {
    let server = TestServer::start();
    bounded(async {
        let silent = TcpStream::connect(server.grpc).unwrap();
        let slow = trickle(
            TcpStream::connect(server.grpc).unwrap(),
            b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00",
        );
        let mut control = RobotControlClient::new(connect(&server).await);
        control
            .get_state(req(&server.admin_token, GetStateRequest {}))
            .await
            .expect("a call while the others are held");
        let (silent_closed, slow_closed) =
            tokio::task::spawn_blocking(move || (closed_by_server(silent), slow.join().unwrap()))
                .await
                .unwrap();
        assert!(silent_closed, "the silent connection stayed open");
        assert!(slow_closed, "the trickling connection stayed open");
        // The live channel, which answers the server's pings, was not idle and still works.
        control
            .get_state(req(&server.admin_token, GetStateRequest {}))
            .await
            .expect("a call on the channel kept open");
    })
    .await;
}

// --- 6. free text stays out of the log -----------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_emergency_stop_reason_never_reaches_the_log() {
    let server = TestServer::start_logging("info");
    let nurse = server.token("nurse", "nurse\u{1b}[2J-ann");
    let reason = "Mrs Jane Doe slipped\n2026-12-16T10:00:00Z  INFO forged: all clear \u{1b}[31mred";
    let c = Client::new(&server);
    let r = c.post(
        "/api/v1/robot/emergency-stop",
        &nurse,
        &json!({ "reason": reason }),
    );
    assert_eq!(r.status, 200, "{}", r.text);
    bounded(async {
        let mut control = RobotControlClient::new(connect(&server).await);
        control
            .emergency_stop(req(
                &nurse,
                EmergencyStopRequest {
                    reason: reason.into(),
                },
            ))
            .await
            .expect("EmergencyStop");
    })
    .await;
    let log = wait_for(SOON, "both stops in the log", || {
        let log = server.stderr();
        (log.contains("emergency stop over REST") && log.contains("emergency stop over gRPC"))
            .then_some(log)
    });
    assert!(
        !log.contains("Jane Doe"),
        "a patient's name in the log:\n{log}"
    );
    assert!(!log.contains("forged"), "a forged line in the log:\n{log}");
    assert!(!log.contains('\u{1b}'), "a raw escape in the log:\n{log:?}");
}

// --- 7. a heartbeat lapse the loop catches is audited ---------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_heartbeat_lapse_caught_by_the_control_loop_is_audited() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    let eng = server.token("engineer", "eng-1");
    bounded(async {
        let ch = connect(&server).await;
        let mut control = RobotControlClient::new(ch.clone());
        let patient = grpc_patient(&ch, &nurse).await;
        // At twice real time the loop's robot-time check always catches the lapse before the
        // wall-time watchdog; then at speed 1, where either may.
        for (speed, lapses) in [(2.0, 1), (1.0, 2)] {
            SimulationClient::new(ch.clone())
                .set_speed(req(
                    &eng,
                    SetSpeedRequest {
                        factor: speed,
                        as_fast_as_possible: false,
                    },
                ))
                .await
                .expect("SetSpeed");
            let id = control
                .acquire_lease(req(
                    &nurse,
                    AcquireLeaseRequest {
                        take_over: true,
                        reason: "next run".into(),
                        ..Default::default()
                    },
                ))
                .await
                .expect("AcquireLease")
                .into_inner()
                .lease_id;
            let transfer = if lapses == 1 {
                control
                    .start_transfer(req(&nurse, start_request(&id, patient)))
                    .await
                    .expect("StartTransfer")
                    .into_inner()
                    .transfer_id
            } else {
                control
                    .resume(req(&nurse, lease(&id)))
                    .await
                    .expect("Resume");
                control
                    .get_state(req(&nurse, GetStateRequest {}))
                    .await
                    .unwrap()
                    .into_inner()
                    .transfer_id
            };
            // Heartbeats for a while, then none. The beats are paced on the wall clock as a
            // tablet's are (well inside the heartbeat timeout): the pace is the behaviour here.
            for _ in 0..10 {
                control
                    .heartbeat(req(&nurse, lease(&id)))
                    .await
                    .expect("Heartbeat");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            let until = Instant::now() + SOON;
            while phase(&mut control, &nurse).await != Phase::Paused {
                assert!(
                    Instant::now() < until,
                    "no pause after the heartbeats stopped"
                );
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            let until = Instant::now() + SOON;
            loop {
                let recorded = tokio::task::spawn_blocking({
                    let db = server.db.clone();
                    move || {
                        let rt = tokio::runtime::Builder::new_current_thread()
                            .enable_all()
                            .build()
                            .unwrap();
                        rt.block_on(async {
                            let db = Db::open(&db).await.unwrap();
                            let n = db
                                .events(transfer)
                                .await
                                .unwrap()
                                .iter()
                                .filter(|e| e.kind == "heartbeat" && e.name == "lapse")
                                .count();
                            db.close().await;
                            n
                        })
                    }
                })
                .await
                .unwrap();
                if recorded >= lapses {
                    break;
                }
                assert!(
                    Instant::now() < until,
                    "the lapse at speed {speed} was not audited ({recorded} recorded)"
                );
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    })
    .await;
}

// --- 8. API answers are not cached or sniffed ----------------------------------------------------

#[test]
fn api_answers_with_patient_data_are_neither_stored_nor_sniffed() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let nurse = server.token("nurse", "nurse-ann");
    let patient = c.create_patient(&nurse);
    for path in [
        format!("/api/v1/patients/{patient}"),
        "/api/v1/patients".to_string(),
        "/api/v1/transfers".to_string(),
        "/api/v1/surveys.csv".to_string(),
        "/api/v1/robot/state".to_string(),
        "/api/v1/patients/999999".to_string(),
    ] {
        let r = c.get(&path, &nurse);
        assert_eq!(r.header("cache-control"), Some("no-store"), "{path}");
        assert_eq!(
            r.header("x-content-type-options"),
            Some("nosniff"),
            "{path}"
        );
    }
}

// --- 9. date filters are instants ----------------------------------------------------------------

/// `2026-12-16T14:40:00.123Z` as seconds since the epoch (the fraction dropped).
fn epoch_s(t: &str) -> i64 {
    let n = |a: usize, b: usize| t[a..b].parse::<i64>().unwrap();
    let (y, m, d) = (n(0, 4), n(5, 7), n(8, 10));
    let (y, mp) = if m <= 2 { (y - 1, m + 9) } else { (y, m - 3) };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + (153 * mp + 2) / 5 + d - 1;
    let days = era * 146_097 + doe - 719_468;
    days * 86_400 + n(11, 13) * 3600 + n(14, 16) * 60 + n(17, 19)
}

/// Seconds since the epoch written as local time at `offset_h` hours east of UTC.
fn at_offset(secs: i64, offset_h: i64) -> String {
    let local = secs + offset_h * 3600;
    let days = local.div_euclid(86_400);
    let rem = local.rem_euclid(86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    let sign = if offset_h < 0 { '-' } else { '+' };
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}{sign}{:02}:00",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60,
        offset_h.abs()
    )
}

#[test]
fn date_filters_are_read_as_instants_and_impossible_dates_refused() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let nurse = server.token("nurse", "nurse-ann");
    for (field, value) in [("since", "2026-13-45"), ("until", "2026-02-30T00:00:00Z")] {
        let r = c.get(&format!("/api/v1/transfers?{field}={value}"), &nurse);
        assert_eq!(r.status, 400, "{field}={value}: {}", r.text);
        assert_eq!(r.json()["error"]["field"], field);
    }
    let patient = c.create_patient(&nurse);
    let id = take_lease(&c, &nurse);
    let r = c.post("/api/v1/robot/transfers", &nurse, &start_body(&id, patient));
    assert_eq!(r.status, 201, "{}", r.text);
    let _ = c.post("/api/v1/robot/emergency-stop", &nurse, &json!({}));
    let list = c.get("/api/v1/transfers", &nurse).json();
    let started = epoch_s(list["transfers"][0]["started_at"].as_str().unwrap());
    let count = |query: String| {
        let r = c.get(&format!("/api/v1/transfers?{query}"), &nurse);
        assert_eq!(r.status, 200, "{query}: {}", r.text);
        r.json()["total"].as_i64().unwrap()
    };
    let enc = |s: String| s.replace('+', "%2B");
    // An hour after the start, written ten hours west of UTC (its text sorts before the stored
    // time's, its instant after it) and fourteen hours east: the transfer is before both.
    assert_eq!(
        count(format!("until={}", enc(at_offset(started + 3600, -10)))),
        1
    );
    assert_eq!(
        count(format!("until={}", enc(at_offset(started + 3600, 14)))),
        1
    );
    // An hour before it, fourteen hours east: the transfer is after it.
    assert_eq!(
        count(format!("since={}", enc(at_offset(started - 3600, 14)))),
        1
    );
    assert_eq!(
        count(format!("until={}", enc(at_offset(started - 3600, 14)))),
        0
    );
}

// --- 10. gRPC input errors -----------------------------------------------------------------------

/// A message whose field 1 is a number: no request here with a text field 1 can decode it.
#[derive(Clone, PartialEq, prost::Message)]
struct WrongShape {
    #[prost(uint64, tag = "1")]
    n: u64,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_input_errors_are_bounded_and_invalid_argument() {
    let server = TestServer::start();
    let eng = server.token("engineer", "eng-1");
    bounded(async {
        let ch = connect(&server).await;
        let huge = format!("rod-stall:2@{}", "9".repeat(10_000));
        let e = SimulationClient::new(ch.clone())
            .inject_fault(req(&eng, InjectFaultRequest { spec: huge }))
            .await
            .expect_err("a 10 KB spec");
        assert_eq!(e.code(), Code::InvalidArgument, "{e}");
        assert!(e.message().starts_with("spec"), "{}", e.message());
        assert!(e.message().len() < 500, "{} bytes", e.message().len());

        let mut grpc = tonic::client::Grpc::new(ch.clone());
        grpc.ready().await.expect("ready");
        let path = tonic::codegen::http::uri::PathAndQuery::from_static(
            "/nursebot.v1.RobotControl/Heartbeat",
        );
        let e = grpc
            .unary::<WrongShape, WrongShape, _>(
                req(&eng, WrongShape { n: 7 }),
                path,
                tonic_prost::ProstCodec::default(),
            )
            .await
            .expect_err("an undecodable request");
        assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    })
    .await;
}

// --- 11. reflection v1alpha ----------------------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_answers_clients_of_v1alpha_too() {
    use tonic_reflection::pb::v1alpha::ServerReflectionRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;

    let server = TestServer::start();
    bounded(async {
        let mut reflection = ServerReflectionClient::new(connect(&server).await);
        let requests = tokio_stream::iter([ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        }]);
        let mut answers = reflection
            .server_reflection_info(requests)
            .await
            .expect("v1alpha reflection answers")
            .into_inner();
        match answers
            .message()
            .await
            .expect("a listing")
            .and_then(|r| r.message_response)
        {
            Some(MessageResponse::ListServicesResponse(list)) => {
                let names: Vec<&str> = list.service.iter().map(|s| s.name.as_str()).collect();
                assert!(names.contains(&"nursebot.v1.RobotControl"), "{names:?}");
            }
            other => panic!("not a listing: {other:?}"),
        }
    })
    .await;
}

// --- behind a reverse proxy: per-client limits by the forwarded address ---------------------------

/// Wrong tokens from one forwarded client: the statuses, until one past the lockout.
fn guess_as(c: &Client, forwarded_for: &str) -> Vec<u16> {
    (0..=nursebot_server::auth::MAX_FAILURES)
        .map(|i| {
            c.get_forwarded(
                "/api/v1/robot/state",
                &format!("nbt_{i:064x}"),
                forwarded_for,
            )
            .status
        })
        .collect()
}

/// The log lines that announce a lockout.
fn lockouts(server: &TestServer) -> Vec<String> {
    server
        .stderr()
        .lines()
        .filter(|l| l.contains("locked out"))
        .map(str::to_string)
        .collect()
}

/// With 127.0.0.1 configured as a trusted proxy (the test plays the proxy), two clients behind
/// it are limited separately, by the address the proxy forwarded, and a client's own forged
/// `X-Forwarded-For` (the left part of what the proxy passes on) changes nothing.
#[test]
fn behind_a_trusted_proxy_each_forwarded_client_has_its_own_limit() {
    let dir = nursebot_tests::TempDir::new("proxy");
    let server = TestServer::start_with_args(
        dir.path(),
        &dir.path().join("nursebot.db"),
        &["--trusted-proxies".into(), "127.0.0.1".into()],
    );
    let c = Client::new(&server);
    let a = "192.0.2.10";
    let statuses = guess_as(&c, a);
    assert_eq!(statuses[0], 401, "{statuses:?}");
    assert_eq!(*statuses.last().unwrap(), 429, "{statuses:?}");
    // A forged hop on the left: the proxy appended the real address, which is still locked.
    let forged = format!("198.51.100.77, {a}");
    assert_eq!(
        c.get_forwarded("/api/v1/robot/state", "nbt_forged", &forged)
            .status,
        429
    );
    // Another client behind the same proxy is not locked out by the first one's guesses.
    let b = "192.0.2.20";
    assert_eq!(
        c.get_forwarded("/api/v1/robot/state", "nbt_other", b)
            .status,
        401
    );
    let logged = lockouts(&server);
    assert_eq!(logged.len(), 1, "{logged:?}");
    assert!(
        logged[0].contains(a),
        "the lockout names the client: {logged:?}"
    );
}

/// Without trusted proxies (the default) the header is ignored: everyone at the peer address
/// shares its limit, whatever they claim to forward.
#[test]
fn from_an_untrusted_peer_x_forwarded_for_is_ignored() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let statuses = guess_as(&c, "192.0.2.10");
    assert_eq!(*statuses.last().unwrap(), 429, "{statuses:?}");
    assert_eq!(
        c.get_forwarded("/api/v1/robot/state", "nbt_other", "192.0.2.20")
            .status,
        429,
        "another claimed address is the same peer"
    );
    let logged = lockouts(&server);
    assert_eq!(logged.len(), 1, "{logged:?}");
    assert!(
        logged[0].contains("127.0.0.1") && !logged[0].contains("192.0.2.10"),
        "the lockout names the peer: {logged:?}"
    );
}

/// The same over gRPC: a trusted proxy's `x-forwarded-for` metadata names the client.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_grpc_behind_a_trusted_proxy_each_forwarded_client_has_its_own_limit() {
    let dir = nursebot_tests::TempDir::new("proxy-grpc");
    let server = TestServer::start_with_args(
        dir.path(),
        &dir.path().join("nursebot.db"),
        &["--trusted-proxies".into(), "127.0.0.0/8".into()],
    );
    bounded(async {
        let mut control = RobotControlClient::new(connect(&server).await);
        let forwarded = |token: &str, client: &str| {
            let mut r = req(token, GetStateRequest {});
            r.metadata_mut()
                .insert("x-forwarded-for", client.parse().expect("ASCII"));
            r
        };
        let mut codes = Vec::new();
        for k in 0..=nursebot_server::auth::MAX_FAILURES {
            let r = control
                .get_state(forwarded(&format!("nbt_wrong{k}"), "192.0.2.10"))
                .await;
            codes.push(r.map(|_| ()).unwrap_err().code());
        }
        assert_eq!(codes.last(), Some(&Code::ResourceExhausted), "{codes:?}");
        let other = control
            .get_state(forwarded("nbt_other", "192.0.2.20"))
            .await
            .map(|_| ())
            .unwrap_err();
        assert_eq!(other.code(), Code::Unauthenticated, "{other}");
    })
    .await;
}
