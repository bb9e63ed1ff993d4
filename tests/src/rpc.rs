//! The gRPC side of the end-to-end tests: a bounded test body, a channel to the server, requests
//! carrying a bearer token, the messages most tests build (surfaces, lease commands), status
//! checks, clients that carry their token on every call, and the lease holder's loops (a
//! heartbeat task; heartbeat-and-poll until a state is reached).

use crate::TestServer;
use nursebot_server::grpc::{AuthedChannel, Bearer};
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_server::proto::{
    AcquireLeaseRequest, CreatePatientRequest, GetStateRequest, LeaseCommand, Phase, RobotState,
    SetSpeedRequest, StartTransferRequest, Surface, SurfaceKind,
};
use std::future::Future;
use std::time::{Duration, Instant};
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status};

/// Longest any one test body may take.
pub const TEST_TIMEOUT: Duration = Duration::from_secs(150);
/// Longest any one unary call may take (the machine is shared and busy).
pub const CALL_TIMEOUT: Duration = Duration::from_secs(30);
/// How often the heartbeat task beats and the drive loop polls: well inside the server's
/// 500 ms heartbeat timeout.
pub const POLL: Duration = Duration::from_millis(20);
/// How often [`Heartbeat`] beats.
pub const HEARTBEAT_EVERY: Duration = Duration::from_millis(50);

/// Runs a test body, failing it if it takes longer than [`TEST_TIMEOUT`].
pub async fn bounded<F: Future>(body: F) -> F::Output {
    tokio::time::timeout(TEST_TIMEOUT, body)
        .await
        .expect("the test timed out")
}

/// A channel to the server's gRPC port, each call bounded by [`CALL_TIMEOUT`].
pub async fn connect(server: &TestServer) -> Channel {
    Endpoint::from_shared(server.grpc_url())
        .expect("a gRPC URL")
        .connect_timeout(Duration::from_secs(5))
        .timeout(CALL_TIMEOUT)
        .connect()
        .await
        .expect("the gRPC listener accepts a connection")
}

/// A request carrying a bearer token.
pub fn req<T>(token: &str, message: T) -> Request<T> {
    let mut r = Request::new(message);
    r.metadata_mut().insert(
        "authorization",
        format!("Bearer {token}").parse().expect("an ASCII token"),
    );
    r
}

/// A surface of this kind at its default seat height.
pub fn surface(kind: SurfaceKind) -> Option<Surface> {
    Some(Surface {
        kind: kind.into(),
        seat_height_mm: None,
    })
}

/// A command carrying the lease id.
pub fn lease(id: &str) -> LeaseCommand {
    LeaseCommand {
        lease_id: id.to_string(),
    }
}

/// Fails unless `result` is an error of `code` whose message mentions `needle`.
pub fn assert_status(result: Result<impl std::fmt::Debug, Status>, code: Code, needle: &str) {
    match result {
        Ok(r) => panic!("expected {code:?} mentioning `{needle}`, got {r:?}"),
        Err(s) => {
            assert_eq!(s.code(), code, "{}", s.message());
            assert!(
                s.message().contains(needle),
                "expected `{needle}` in {:?}",
                s.message()
            );
        }
    }
}

/// The control client carrying its token on every call.
pub type Control = RobotControlClient<AuthedChannel>;

/// The clients a user's script holds, each carrying the user's token.
pub struct Clients {
    /// RobotControl.
    pub control: Control,
    /// Records.
    pub records: RecordsClient<AuthedChannel>,
    /// Simulation.
    pub sim: SimulationClient<AuthedChannel>,
}

/// Clients of the server for a token, over one channel.
pub async fn clients(server: &TestServer, token: &str) -> Clients {
    let channel = connect(server).await;
    let bearer = Bearer::new(token).expect("a valid token");
    Clients {
        control: RobotControlClient::with_interceptor(channel.clone(), bearer.clone()),
        records: RecordsClient::with_interceptor(channel.clone(), bearer.clone()),
        sim: SimulationClient::with_interceptor(channel, bearer),
    }
}

/// The robot's state.
pub async fn state(c: &mut Control) -> RobotState {
    c.get_state(GetStateRequest {})
        .await
        .expect("GetState")
        .into_inner()
}

/// Creates a patient (ward W2-07, 1700 mm, 72 kg) and returns its id.
pub async fn create_patient(records: &mut RecordsClient<AuthedChannel>) -> i64 {
    records
        .create_patient(CreatePatientRequest {
            ward_code: "W2-07".into(),
            height_mm: 1700.0,
            weight_kg: 72.0,
        })
        .await
        .expect("CreatePatient")
        .into_inner()
        .id
}

/// Takes the lease, starts a chair-to-bed transfer of `patient` (over `distance_m` when given)
/// and returns the lease id and the transfer's id.
pub async fn start_chair_to_bed(
    control: &mut Control,
    patient: i64,
    distance_m: Option<f64>,
) -> (String, i64) {
    let lease_id = control
        .acquire_lease(AcquireLeaseRequest::default())
        .await
        .expect("AcquireLease")
        .into_inner()
        .lease_id;
    let started = control
        .start_transfer(StartTransferRequest {
            lease_id: lease_id.clone(),
            patient_id: patient,
            from: surface(SurfaceKind::Chair),
            to: surface(SurfaceKind::Bed),
            distance_m,
        })
        .await
        .expect("StartTransfer")
        .into_inner();
    (lease_id, started.transfer_id)
}

/// How [`drive`] treats the lease holder's part.
#[derive(Debug, Clone, Copy)]
pub struct Drive {
    /// Confirm the sling when the robot waits for it.
    pub confirm_sling: bool,
    /// A refused heartbeat fails the test (off where the test takes the lease away or makes
    /// the server refuse on purpose).
    pub beats_must_pass: bool,
}

impl Drive {
    /// Confirms the sling; every heartbeat must pass.
    pub const CONFIRMING: Drive = Drive {
        confirm_sling: true,
        beats_must_pass: true,
    };
    /// Confirms the sling; a refused heartbeat is no failure (the test makes the server refuse).
    pub const TOLERANT: Drive = Drive {
        confirm_sling: true,
        beats_must_pass: false,
    };
}

/// Heartbeats and polls every [`POLL`] until `done` holds of the state, as the lease holder
/// would; fails after `timeout` naming the phase it is stuck in.
pub async fn drive(
    c: &mut Control,
    lease_id: &str,
    how: Drive,
    timeout: Duration,
    mut done: impl FnMut(&RobotState) -> bool,
) -> RobotState {
    let until = Instant::now() + timeout;
    loop {
        let beat = c.heartbeat(lease(lease_id)).await;
        if how.beats_must_pass {
            beat.expect("Heartbeat");
        }
        let s = state(c).await;
        if done(&s) {
            return s;
        }
        if how.confirm_sling && s.phase == Phase::AwaitingSling as i32 {
            c.confirm_sling(lease(lease_id))
                .await
                .expect("ConfirmSling");
        }
        assert!(
            Instant::now() < until,
            "still {} ({}) at robot time {:.1} s after {timeout:?}",
            s.phase_name,
            s.fault_code,
            s.robot_time_s
        );
        tokio::time::sleep(POLL).await;
    }
}

/// Sends the lease holder's heartbeat every [`HEARTBEAT_EVERY`] until dropped.
pub struct Heartbeat(tokio::task::JoinHandle<()>);

impl Heartbeat {
    /// Starts beating `lease_id` with `token` over this client's channel.
    pub fn start(control: &RobotControlClient<Channel>, token: &str, lease_id: &str) -> Self {
        let mut control = control.clone();
        let (token, lease_id) = (token.to_string(), lease_id.to_string());
        Self(tokio::spawn(async move {
            loop {
                if let Err(e) = control.heartbeat(req(&token, lease(&lease_id))).await {
                    eprintln!("heartbeat refused: {e}");
                }
                tokio::time::sleep(HEARTBEAT_EVERY).await;
            }
        }))
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Sets the simulated robot's speed over gRPC as an engineer's script would, from a test that
/// has no runtime of its own (REST and browser tests).
pub fn set_speed_blocking(
    server: &TestServer,
    engineer: &str,
    factor: f64,
    as_fast_as_possible: bool,
) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a runtime");
    rt.block_on(async {
        SimulationClient::new(connect(server).await)
            .set_speed(req(
                engineer,
                SetSpeedRequest {
                    factor,
                    as_fast_as_possible,
                },
            ))
            .await
            .expect("SetSpeed");
    });
}
