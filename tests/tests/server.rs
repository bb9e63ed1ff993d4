//! The server's life: kill -9 in the middle of a transfer and restart (records intact, the
//! transfer marked interrupted, the robot recovery-required and the recovery lowering working),
//! and a clean SIGTERM shutdown.

use nursebot_server::db::Db;
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_server::proto::{
    AcquireLeaseRequest, CreatePatientRequest, GetStateRequest, LeaseCommand, Phase, RobotState,
    SetSpeedRequest, StartTransferRequest, Surface, SurfaceCommand, SurfaceKind,
};
use nursebot_server::robot::TELEMETRY_BATCH_S;
use nursebot_tests::TestServer;
use std::time::{Duration, Instant};
use tonic::Request;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

#[derive(Clone)]
struct Bearer(MetadataValue<Ascii>);

impl Interceptor for Bearer {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, tonic::Status> {
        req.metadata_mut().insert("authorization", self.0.clone());
        Ok(req)
    }
}

type Control = RobotControlClient<InterceptedService<Channel, Bearer>>;

struct Clients {
    control: Control,
    records: RecordsClient<InterceptedService<Channel, Bearer>>,
    sim: SimulationClient<InterceptedService<Channel, Bearer>>,
}

async fn clients(server: &TestServer, token: &str) -> Clients {
    let channel = Channel::from_shared(server.grpc_url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let bearer = Bearer(format!("Bearer {token}").parse().unwrap());
    Clients {
        control: RobotControlClient::with_interceptor(channel.clone(), bearer.clone()),
        records: RecordsClient::with_interceptor(channel.clone(), bearer.clone()),
        sim: SimulationClient::with_interceptor(channel, bearer),
    }
}

async fn state(c: &mut Control) -> RobotState {
    c.get_state(GetStateRequest {}).await.unwrap().into_inner()
}

/// Heartbeats while polling until the phase is `want`; confirms the sling on the way if asked.
async fn drive_until(
    c: &mut Control,
    lease: &str,
    want: Phase,
    confirm: bool,
    timeout: Duration,
) -> RobotState {
    let until = Instant::now() + timeout;
    loop {
        c.heartbeat(LeaseCommand {
            lease_id: lease.into(),
        })
        .await
        .unwrap();
        let s = state(c).await;
        if s.phase == want as i32 {
            return s;
        }
        if confirm && s.phase == Phase::AwaitingSling as i32 {
            c.confirm_sling(LeaseCommand {
                lease_id: lease.into(),
            })
            .await
            .unwrap();
        }
        assert!(
            Instant::now() < until,
            "phase {} after {timeout:?}, wanted {want:?}",
            s.phase_name
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn chair() -> Option<Surface> {
    Some(Surface {
        kind: SurfaceKind::Chair as i32,
        seat_height_mm: None,
    })
}

fn bed() -> Option<Surface> {
    Some(Surface {
        kind: SurfaceKind::Bed as i32,
        seat_height_mm: None,
    })
}

/// Starts a transfer at a speed factor and drives it into the lift; returns the lease, the
/// transfer id and the last state seen.
async fn into_the_lift(server: &TestServer, factor: f64) -> (Clients, String, i64, RobotState) {
    let nurse = server.token("nurse", "Nurse A");
    let engineer = server.token("engineer", "Engineer B");
    let mut eng = clients(server, &engineer).await;
    eng.sim
        .set_speed(SetSpeedRequest {
            factor,
            as_fast_as_possible: false,
        })
        .await
        .unwrap();
    let mut c = clients(server, &nurse).await;
    let patient = c
        .records
        .create_patient(CreatePatientRequest {
            ward_code: "W2-07".into(),
            height_mm: 1700.0,
            weight_kg: 72.0,
        })
        .await
        .unwrap()
        .into_inner();
    let lease = c
        .control
        .acquire_lease(AcquireLeaseRequest {
            holder: "Nurse A".into(),
            take_over: false,
            reason: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .lease_id;
    let started = c
        .control
        .start_transfer(StartTransferRequest {
            lease_id: lease.clone(),
            patient_id: patient.id,
            from: chair(),
            to: bed(),
            distance_m: Some(1.5),
        })
        .await
        .unwrap()
        .into_inner();
    drive_until(
        &mut c.control,
        &lease,
        Phase::Lift,
        true,
        Duration::from_secs(60),
    )
    .await;
    // Well into the lift: the person is off the seat.
    let until = Instant::now() + Duration::from_millis(600);
    let mut last = state(&mut c.control).await;
    while Instant::now() < until {
        c.control
            .heartbeat(LeaseCommand {
                lease_id: lease.clone(),
            })
            .await
            .unwrap();
        last = state(&mut c.control).await;
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(last.phase, Phase::Lift as i32, "{}", last.phase_name);
    (c, lease, started.transfer_id, last)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_mid_lift_then_restart_keeps_the_records_and_requires_recovery() {
    let mut server = TestServer::start();
    let (_c, _lease, transfer_id, last) = into_the_lift(&server, 20.0).await;
    server.kill9();

    // The database survived the kill.
    let db = Db::open(&server.db).await.unwrap();
    assert_eq!(db.integrity_check().await.unwrap(), "ok");
    let t = db.transfer(transfer_id).await.unwrap();
    assert_eq!(t.outcome, "in_progress");
    let events = db.events(transfer_id).await.unwrap();
    assert!(events.iter().any(|e| e.kind == "phase" && e.name == "lift"));
    assert!(
        events
            .iter()
            .any(|e| e.kind == "command" && e.name == "confirm_sling" && e.user_id.is_some())
    );
    // Telemetry lost is at most one batch interval (plus a storage period) before the last state seen.
    let rows = db.telemetry(transfer_id).await.unwrap();
    let last_row = rows.last().expect("telemetry was stored").robot_time_s;
    assert!(
        last_row >= last.robot_time_s - TELEMETRY_BATCH_S - 0.05,
        "last stored {last_row} s, last seen {} s",
        last.robot_time_s
    );
    db.close().await;

    // Restart on the same database: not a first start, the transfer interrupted, recovery required.
    let server = TestServer::start_on(&server.dir.clone(), &server.db.clone());
    assert!(server.admin_token.is_empty());
    let nurse = server.token("nurse", "Nurse C");
    let engineer = server.token("engineer", "Engineer D");
    let mut eng = clients(&server, &engineer).await;
    eng.sim
        .set_speed(SetSpeedRequest {
            factor: 0.0,
            as_fast_as_possible: true,
        })
        .await
        .unwrap();
    let mut c = clients(&server, &nurse).await;
    let s = state(&mut c.control).await;
    assert_eq!(s.phase, Phase::RecoveryRequired as i32, "{}", s.phase_name);
    assert!(s.person_in_sling);
    let db = Db::open(&server.db).await.unwrap();
    assert_eq!(
        db.transfer(transfer_id).await.unwrap().outcome,
        "interrupted"
    );
    assert!(
        db.events(transfer_id)
            .await
            .unwrap()
            .iter()
            .any(|e| e.kind == "transfer" && e.name == "interrupted")
    );

    // The recovery lowering works.
    let lease = c
        .control
        .acquire_lease(AcquireLeaseRequest {
            holder: "Nurse C".into(),
            take_over: false,
            reason: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .lease_id;
    let reply = c
        .control
        .recover(SurfaceCommand {
            lease_id: lease.clone(),
            surface: chair(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.phase, Phase::Recovering as i32);
    drive_until(
        &mut c.control,
        &lease,
        Phase::Recovered,
        false,
        Duration::from_secs(60),
    )
    .await;
    assert!(!state(&mut c.control).await.person_in_sling);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_brings_the_robot_to_a_braked_hold_and_closes_cleanly() {
    let mut server = TestServer::start();
    let (_c, _lease, transfer_id, _) = into_the_lift(&server, 5.0).await;
    assert!(
        server.terminate(),
        "the server exits cleanly on SIGTERM: {}",
        server.stderr()
    );
    let db = Db::open(&server.db).await.unwrap();
    assert_eq!(db.integrity_check().await.unwrap(), "ok");
    let events = db.events(transfer_id).await.unwrap();
    // It paused (ramped down and braked) before stopping.
    assert!(
        events
            .iter()
            .any(|e| e.kind == "phase" && e.name == "paused"),
        "{events:?}"
    );
    assert!(server.stderr().contains("braked hold"));
}
