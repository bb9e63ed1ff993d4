//! The gRPC API end to end: the real `nursebot serve` on free loopback ports with a fresh database,
//! driven through the generated clients the way an engineer's script or the nurse's tablet would.
//! Every test is bounded in time.

use nursebot_server::proto::kinematics_client::KinematicsClient;
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_server::proto::telemetry_client::TelemetryClient;
use nursebot_server::proto::{
    AcquireLeaseRequest, CreatePatientRequest, EmergencyStopRequest, ForwardKinematicsRequest,
    GetStateRequest, GetTransferRequest, InjectFaultRequest, ListTransfersRequest, Phase,
    PlanTransferReply, PlanTransferRequest, PoseRequest, RobotState, SetSpeedRequest,
    StartTransferRequest, StreamStateRequest, StreamTelemetryRequest, SubmitSurveyRequest, Surface,
    SurfaceKind, TransferDetail, WorkspaceRequest,
};
use nursebot_tests::TestServer;
use nursebot_tests::rpc::{Heartbeat, assert_status, bounded, connect, lease, req, surface};
use std::time::{Duration, Instant};
use tonic::Code;
use tonic::transport::Channel;

/// How long, in robot time, a resumed transfer with its heartbeat must stay moving: longer
/// than the server's 500 ms heartbeat timeout.
const STAYS_MOVING_S: f64 = 0.8;
/// The robot time between two samples of the lift in motion.
const LIFT_SAMPLE_S: f64 = 1.0;
/// The robot time between two samples of the stopped robot.
const STOPPED_SAMPLE_S: f64 = 2.0;

/// Clients of every service over one channel.
#[derive(Clone)]
struct Api {
    control: RobotControlClient<Channel>,
    records: RecordsClient<Channel>,
    sim: SimulationClient<Channel>,
    kin: KinematicsClient<Channel>,
    telemetry: TelemetryClient<Channel>,
}

impl Api {
    async fn new(server: &TestServer) -> Self {
        let ch = connect(server).await;
        Self {
            control: RobotControlClient::new(ch.clone()),
            records: RecordsClient::new(ch.clone()),
            sim: SimulationClient::new(ch.clone()),
            kin: KinematicsClient::new(ch.clone()),
            telemetry: TelemetryClient::new(ch),
        }
    }

    async fn state(&mut self, token: &str) -> RobotState {
        self.control
            .get_state(req(token, GetStateRequest {}))
            .await
            .expect("GetState")
            .into_inner()
    }

    /// The first state at least `dt_s` of robot time after `from`: a sample of the motion that
    /// does not depend on how fast the machine runs the loop.
    async fn state_after(&mut self, token: &str, from: &RobotState, dt_s: f64) -> RobotState {
        loop {
            let s = self.state(token).await;
            if s.robot_time_s >= from.robot_time_s + dt_s {
                return s;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    /// Polls the state until the phase is `want`; fails on a phase in `never` or after `within`.
    async fn wait_for(
        &mut self,
        token: &str,
        want: Phase,
        never: &[Phase],
        within: Duration,
    ) -> RobotState {
        let until = Instant::now() + within;
        loop {
            let s = self.state(token).await;
            if s.phase() == want {
                return s;
            }
            assert!(
                !never.contains(&s.phase()),
                "waiting for {want:?}, the robot went {:?} (fault `{}`: {})",
                s.phase(),
                s.fault_code,
                s.fault_advice
            );
            assert!(
                Instant::now() < until,
                "no {want:?} within {within:?}; last state {s:?}"
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    async fn create_patient(&mut self, token: &str) -> i64 {
        self.records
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

    async fn acquire(&mut self, token: &str) -> String {
        self.control
            .acquire_lease(req(token, AcquireLeaseRequest::default()))
            .await
            .expect("AcquireLease")
            .into_inner()
            .lease_id
    }

    async fn start_chair_to_bed(&mut self, token: &str, lease_id: &str, patient: i64) -> i64 {
        let request = StartTransferRequest {
            lease_id: lease_id.to_string(),
            patient_id: patient,
            from: surface(SurfaceKind::Chair),
            to: surface(SurfaceKind::Bed),
            distance_m: None,
        };
        let reply = self
            .control
            .start_transfer(req(token, request))
            .await
            .unwrap_or_else(|e| panic!("StartTransfer: {e}"))
            .into_inner();
        assert_eq!(reply.phase(), Phase::Approach);
        assert!(reply.planned_duration_s > 0.0);
        reply.transfer_id
    }

    /// PlanTransfer.
    async fn plan(&mut self, token: &str, request: PlanTransferRequest) -> PlanTransferReply {
        self.kin
            .plan_transfer(req(token, request))
            .await
            .expect("PlanTransfer")
            .into_inner()
    }

    async fn set_speed(&mut self, token: &str, factor: f64, as_fast_as_possible: bool) {
        let reply = self
            .sim
            .set_speed(req(
                token,
                SetSpeedRequest {
                    factor,
                    as_fast_as_possible,
                },
            ))
            .await
            .expect("SetSpeed")
            .into_inner();
        assert_eq!(reply.as_fast_as_possible, as_fast_as_possible);
    }
}

/// The phases a transfer that should go through never reaches.
const GONE_WRONG: [Phase; 7] = [
    Phase::Paused,
    Phase::Held,
    Phase::EmergencyStopped,
    Phase::Aborting,
    Phase::AbortHold,
    Phase::Aborted,
    Phase::RecoveryRequired,
];

/// A whole chair-to-bed transfer as fast as the loop goes, scripted as an engineer would: patient,
/// lease, speed, start, heartbeat, sling, completion. Returns the patient and the transfer once the
/// record shows it completed (the records follow the loop's events a moment later).
async fn completed_transfer(api: &mut Api, nurse: &str, engineer: &str) -> (i64, i64) {
    let patient = api.create_patient(nurse).await;
    let lease_id = api.acquire(nurse).await;
    assert!(lease_id.starts_with("lease_"), "{lease_id}");
    api.set_speed(engineer, 0.0, true).await;
    assert_eq!(api.state(engineer).await.speed_factor, 0.0);

    let transfer = api.start_chair_to_bed(nurse, &lease_id, patient).await;
    let beat = Heartbeat::start(&api.control, nurse, &lease_id);
    let waiting = api
        .wait_for(
            nurse,
            Phase::AwaitingSling,
            &GONE_WRONG,
            Duration::from_secs(60),
        )
        .await;
    assert_eq!(waiting.transfer_id, transfer);
    let lifted = api
        .control
        .confirm_sling(req(nurse, lease(&lease_id)))
        .await
        .expect("ConfirmSling")
        .into_inner();
    assert_eq!(lifted.phase(), Phase::Lift);
    assert_eq!(lifted.phase_name, "lift");
    api.wait_for(
        nurse,
        Phase::Completed,
        &GONE_WRONG,
        Duration::from_secs(60),
    )
    .await;
    drop(beat);

    let until = Instant::now() + Duration::from_secs(10);
    loop {
        let t = api
            .records
            .get_transfer(req(
                nurse,
                GetTransferRequest {
                    transfer_id: transfer,
                },
            ))
            .await
            .expect("GetTransfer")
            .into_inner()
            .transfer
            .expect("the transfer");
        if t.outcome == "completed" {
            return (patient, transfer);
        }
        assert!(
            Instant::now() < until,
            "the record never showed the transfer completed: {t:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn transfer_detail(api: &mut Api, token: &str, transfer_id: i64) -> TransferDetail {
    api.records
        .get_transfer(req(token, GetTransferRequest { transfer_id }))
        .await
        .expect("GetTransfer")
        .into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scripted_transfer_runs_to_completion_and_is_recorded_with_its_survey() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    let engineer = server.token("engineer", "eng-bo");
    bounded(async {
        let mut api = Api::new(&server).await;
        let (patient, transfer) = completed_transfer(&mut api, &nurse, &engineer).await;
        // The stage summaries are stored a moment after the outcome.
        let until = Instant::now() + Duration::from_secs(10);
        let detail = loop {
            let detail = transfer_detail(&mut api, &nurse, transfer).await;
            if detail.stages.len() >= 3 || Instant::now() >= until {
                break detail;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        };
        assert!(detail.survey.is_none());
        let t = detail.transfer.expect("the transfer");
        assert_eq!(
            (t.patient_id, t.from_kind.as_str(), t.to_kind.as_str()),
            (patient, "chair", "bed")
        );
        assert!(!t.ended_at.is_empty());
        let stages: Vec<&str> = detail.stages.iter().map(|s| s.stage.as_str()).collect();
        // Core bug (reported; see `the_record_keeps_all_four_stages_of_a_completed_transfer`): the
        // `lower` summary is dropped, so only the first three are required here.
        assert!(
            stages.len() >= 3 && stages[..3] == ["approach", "lift", "steady_transport"],
            "{stages:?}"
        );
        assert!(
            detail
                .stages
                .iter()
                .all(|s| s.end_s > s.start_s && s.max_force_n.len() == 4)
        );
        assert!(detail.faults.is_empty(), "{:?}", detail.faults);

        let survey = api
            .records
            .submit_survey(req(
                &nurse,
                SubmitSurveyRequest {
                    transfer_id: transfer,
                    starting: "good".into(),
                    lifting: "acceptable".into(),
                    steady: "comfortable".into(),
                    lowering: "good".into(),
                    overall: "good".into(),
                    comment: "smooth".into(),
                },
            ))
            .await
            .expect("SubmitSurvey")
            .into_inner();
        assert_eq!(survey.transfer_id, transfer);
        let again = api
            .records
            .submit_survey(req(
                &nurse,
                SubmitSurveyRequest {
                    transfer_id: transfer,
                    starting: "good".into(),
                    lifting: "good".into(),
                    steady: "good".into(),
                    lowering: "good".into(),
                    overall: "good".into(),
                    comment: String::new(),
                },
            ))
            .await;
        assert_status(again, Code::AlreadyExists, "already has a survey");

        let detail = transfer_detail(&mut api, &nurse, transfer).await;
        assert_eq!(
            detail.transfer.as_ref().map(|t| t.outcome.as_str()),
            Some("completed")
        );
        let s = detail.survey.expect("the survey");
        assert_eq!(
            (s.lifting.as_str(), s.steady.as_str(), s.comment.as_str()),
            ("acceptable", "comfortable", "smooth")
        );

        let list = api
            .records
            .list_transfers(req(
                &nurse,
                ListTransfersRequest {
                    patient_id: patient,
                    outcome: "completed".into(),
                    ..Default::default()
                },
            ))
            .await
            .expect("ListTransfers")
            .into_inner();
        assert_eq!(list.total, 1);
        assert_eq!(
            list.transfers.iter().map(|t| t.id).collect::<Vec<_>>(),
            [transfer]
        );
        assert_eq!(api.state(&nurse).await.transfer_id, 0);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_record_keeps_all_four_stages_of_a_completed_transfer() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    let engineer = server.token("engineer", "eng-bo");
    bounded(async {
        let mut api = Api::new(&server).await;
        let (_, transfer) = completed_transfer(&mut api, &nurse, &engineer).await;
        let until = Instant::now() + Duration::from_secs(5);
        loop {
            let detail = transfer_detail(&mut api, &nurse, transfer).await;
            let stages: Vec<&str> = detail.stages.iter().map(|s| s.stage.as_str()).collect();
            if stages == ["approach", "lift", "steady_transport", "lower"] {
                return;
            }
            assert!(Instant::now() < until, "the record keeps only {stages:?}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_from_the_parked_robot_is_not_refused_for_sensor_noise() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    bounded(async {
        let mut api = Api::new(&server).await;
        for _ in 0..20 {
            let plan = api
                .kin
                .plan_transfer(req(
                    &nurse,
                    PlanTransferRequest {
                        height_mm: 1700.0,
                        weight_kg: 70.0,
                        from: surface(SurfaceKind::Chair),
                        to: surface(SurfaceKind::Bed),
                        ..Default::default()
                    },
                ))
                .await
                .expect("PlanTransfer")
                .into_inner();
            assert!(plan.feasible, "{}", plan.reason);
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_reports_every_service_serving_and_reflection_lists_them() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

    let server = TestServer::start();
    bounded(async {
        let ch = connect(&server).await;
        let services = [
            "nursebot.v1.RobotControl",
            "nursebot.v1.Telemetry",
            "nursebot.v1.Simulation",
            "nursebot.v1.Kinematics",
            "nursebot.v1.Records",
        ];
        let mut health = HealthClient::new(ch.clone());
        for service in [
            "",
            services[0],
            services[1],
            services[2],
            services[3],
            services[4],
        ] {
            let status = health
                .check(HealthCheckRequest {
                    service: service.to_string(),
                })
                .await
                .unwrap_or_else(|e| panic!("health of `{service}`: {e}"))
                .into_inner()
                .status();
            assert_eq!(status, ServingStatus::Serving, "`{service}`");
        }
        let unknown = health
            .check(HealthCheckRequest {
                service: "nursebot.v1.Nothing".into(),
            })
            .await;
        assert_eq!(unknown.map(|_| ()).unwrap_err().code(), Code::NotFound);

        let mut reflection = ServerReflectionClient::new(ch);
        let asks = [
            MessageRequest::ListServices(String::new()),
            MessageRequest::FileContainingSymbol("nursebot.v1.RobotControl".into()),
        ];
        let requests = tokio_stream::iter(asks.map(|m| ServerReflectionRequest {
            host: String::new(),
            message_request: Some(m),
        }));
        let mut answers = reflection
            .server_reflection_info(requests)
            .await
            .expect("reflection answers")
            .into_inner();
        match answers
            .message()
            .await
            .expect("a listing")
            .and_then(|r| r.message_response)
        {
            Some(MessageResponse::ListServicesResponse(list)) => {
                let names: Vec<&str> = list.service.iter().map(|s| s.name.as_str()).collect();
                for s in services.iter().chain(&["grpc.health.v1.Health"]) {
                    assert!(names.contains(s), "{s} not in {names:?}");
                }
            }
            other => panic!("expected a service list, got {other:?}"),
        }
        match answers
            .message()
            .await
            .expect("a file")
            .and_then(|r| r.message_response)
        {
            Some(MessageResponse::FileDescriptorResponse(files)) => {
                assert!(!files.file_descriptor_proto.is_empty());
            }
            other => panic!("expected a file descriptor, got {other:?}"),
        }
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_need_a_token_and_a_role_that_may_make_them() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    let reviewer = server.token("reviewer", "rev-cy");
    let engineer = server.token("engineer", "eng-bo");
    bounded(async {
        let mut api = Api::new(&server).await;
        let anonymous = api.control.get_state(GetStateRequest {}).await;
        assert_status(anonymous, Code::Unauthenticated, "Bearer");
        let guessed = api
            .control
            .get_state(req("nbt_0000", GetStateRequest {}))
            .await;
        assert_status(guessed, Code::Unauthenticated, "token");
        let anonymous_stream = api
            .control
            .stream_state(StreamStateRequest { rate_hz: 0.0 })
            .await;
        assert_status(anonymous_stream.map(|_| ()), Code::Unauthenticated, "token");

        let take = api
            .control
            .acquire_lease(req(&reviewer, AcquireLeaseRequest::default()))
            .await;
        assert_status(
            take,
            Code::PermissionDenied,
            "AcquireLease: the reviewer role",
        );
        let start = api
            .control
            .start_transfer(req(
                &reviewer,
                StartTransferRequest {
                    lease_id: "lease_x".into(),
                    patient_id: 1,
                    from: surface(SurfaceKind::Chair),
                    to: surface(SurfaceKind::Bed),
                    distance_m: None,
                },
            ))
            .await;
        assert_status(start, Code::PermissionDenied, "nurse, engineer, admin");
        let speed = api
            .sim
            .set_speed(req(
                &nurse,
                SetSpeedRequest {
                    factor: 10.0,
                    as_fast_as_possible: false,
                },
            ))
            .await;
        assert_status(speed, Code::PermissionDenied, "the nurse role");
        let stream = api
            .telemetry
            .stream_telemetry(req(&reviewer, StreamTelemetryRequest::default()))
            .await;
        assert_status(
            stream.map(|_| ()),
            Code::PermissionDenied,
            "StreamTelemetry",
        );
        let patients = api
            .records
            .list_patients(req(&engineer, Default::default()))
            .await;
        assert_status(patients, Code::PermissionDenied, "the engineer role");
        let survey = api
            .records
            .submit_survey(req(&reviewer, SubmitSurveyRequest::default()))
            .await;
        assert_status(survey, Code::PermissionDenied, "nurse");

        // Any role may stop the robot and look at it, and use the model.
        let stop = api
            .control
            .emergency_stop(req(
                &reviewer,
                EmergencyStopRequest {
                    reason: "drill".into(),
                },
            ))
            .await
            .expect("EmergencyStop by a reviewer")
            .into_inner();
        assert_eq!(stop.phase(), Phase::EmergencyStopped);
        let seen = api.state(&reviewer).await;
        assert_eq!(seen.phase(), Phase::EmergencyStopped);
        assert_eq!(seen.fault_code, "emergency_stop");
        assert!(!seen.fault_advice.is_empty());
        api.kin
            .pose(req(
                &reviewer,
                PoseRequest {
                    x_m: 0.0,
                    z_m: 0.46,
                    ..Default::default()
                },
            ))
            .await
            .expect("Pose by a reviewer");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn repeated_wrong_tokens_are_rate_limited() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    bounded(async {
        let mut api = Api::new(&server).await;
        let mut codes = Vec::new();
        for k in 0..12 {
            let r = api
                .control
                .get_state(req(&format!("nbt_wrong{k}"), GetStateRequest {}))
                .await;
            codes.push(r.map(|_| ()).unwrap_err().code());
        }
        assert!(
            codes[..10].iter().all(|c| *c == Code::Unauthenticated),
            "{codes:?}"
        );
        assert_eq!(codes[10..], [Code::ResourceExhausted; 2]);
        // The peer's wrong tokens are refused for a while; a good token still gets in (behind
        // a NAT the guesser's address is the nurse's too).
        api.control
            .get_state(req(&nurse, GetStateRequest {}))
            .await
            .expect("a good token from a locked-out address");
        let wrong = api
            .control
            .get_state(req("nbt_wrong", GetStateRequest {}))
            .await;
        assert_status(wrong, Code::ResourceExhausted, "wait");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_lease_is_taken_over_only_with_a_reason_and_the_old_id_stops_working() {
    let server = TestServer::start();
    let ann = server.token("nurse", "nurse-ann");
    let bo = server.token("nurse", "nurse-bo");
    bounded(async {
        let mut api = Api::new(&server).await;
        let first = api.acquire(&ann).await;
        let refused = api
            .control
            .acquire_lease(req(&bo, AcquireLeaseRequest::default()))
            .await;
        assert_status(refused, Code::FailedPrecondition, "nurse-ann");
        let no_reason = api
            .control
            .acquire_lease(req(
                &bo,
                AcquireLeaseRequest {
                    take_over: true,
                    ..Default::default()
                },
            ))
            .await;
        assert_status(no_reason, Code::InvalidArgument, "reason");
        let taken = api
            .control
            .acquire_lease(req(
                &bo,
                AcquireLeaseRequest {
                    holder: String::new(),
                    take_over: true,
                    reason: "ann was called away".into(),
                },
            ))
            .await
            .expect("a take-over with a reason")
            .into_inner();
        assert_eq!(taken.holder, "nurse-bo");
        assert_ne!(taken.lease_id, first);

        let stale = api.control.confirm_sling(req(&ann, lease(&first))).await;
        assert_status(stale, Code::FailedPrecondition, "held by nurse-bo");
        let stale_beat = api.control.heartbeat(req(&ann, lease(&first))).await;
        assert_status(stale_beat, Code::FailedPrecondition, "lease");
        let beat = api
            .control
            .heartbeat(req(&bo, lease(&taken.lease_id)))
            .await
            .expect("the new holder's heartbeat")
            .into_inner();
        assert_eq!(beat.heartbeat_timeout_ms, 500.0);

        // The state shows who holds the lease to everyone, its id only to the holder.
        let to_ann = api.state(&ann).await.lease.expect("a lease");
        assert_eq!(
            (to_ann.holder.as_str(), to_ann.lease_id.as_str()),
            ("nurse-bo", "")
        );
        let to_bo = api.state(&bo).await.lease.expect("a lease");
        assert_eq!(to_bo.lease_id, taken.lease_id);

        let released = api
            .control
            .release_lease(req(&bo, lease(&taken.lease_id)))
            .await
            .expect("ReleaseLease")
            .into_inner();
        assert!(released.lease_id.is_empty() && released.holder.is_empty());
        assert_eq!(api.acquire(&ann).await.len(), first.len());
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lapsed_heartbeat_pauses_the_robot_and_a_resume_goes_on() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    bounded(async {
        let mut api = Api::new(&server).await;
        let patient = api.create_patient(&nurse).await;
        let lease_id = api.acquire(&nurse).await;
        assert_eq!(api.state(&nurse).await.speed_factor, 1.0);
        let sent = Instant::now();
        api.start_chair_to_bed(&nurse, &lease_id, patient).await;
        // No heartbeat from here on.
        let paused = api
            .wait_for(
                &nurse,
                Phase::Paused,
                &[Phase::Held, Phase::EmergencyStopped, Phase::AwaitingSling],
                // Generous on a busy machine; the lower bound below is the behaviour.
                Duration::from_secs(20),
            )
            .await;
        let after = sent.elapsed();
        assert!(
            after >= Duration::from_millis(450),
            "paused after only {after:?}, before the heartbeat could lapse"
        );
        assert_eq!(paused.stage, "approach");

        let _beat = Heartbeat::start(&api.control, &nurse, &lease_id);
        let resumed = api
            .control
            .resume(req(&nurse, lease(&lease_id)))
            .await
            .expect("Resume")
            .into_inner();
        assert_eq!(resumed.phase(), Phase::Approach);
        // With the heartbeat going the robot stays in approach for longer than the heartbeat
        // timeout (at speed 1, robot time is wall time).
        let from = api.state(&nurse).await;
        let mut now = from.clone();
        while now.robot_time_s < from.robot_time_s + STAYS_MOVING_S {
            assert_eq!(now.phase(), Phase::Approach, "{now:?}");
            now = api.state(&nurse).await;
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(now.phase(), Phase::Approach, "{now:?}");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_emergency_stop_from_another_client_stops_the_lift_at_once() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    let engineer = server.token("engineer", "eng-bo");
    let reviewer = server.token("reviewer", "rev-cy");
    bounded(async {
        let mut api = Api::new(&server).await;
        let mut other = Api::new(&server).await;
        let patient = api.create_patient(&nurse).await;
        let lease_id = api.acquire(&nurse).await;
        api.set_speed(&engineer, 20.0, false).await;
        api.start_chair_to_bed(&nurse, &lease_id, patient).await;
        let _beat = Heartbeat::start(&api.control, &nurse, &lease_id);
        api.wait_for(
            &nurse,
            Phase::AwaitingSling,
            &GONE_WRONG,
            Duration::from_secs(60),
        )
        .await;
        let lift = api
            .control
            .confirm_sling(req(&nurse, lease(&lease_id)))
            .await
            .expect("ConfirmSling")
            .into_inner();
        assert_eq!(lift.phase(), Phase::Lift);

        // Mid-lift, something moves.
        let a = api.state(&nurse).await;
        let b = api.state_after(&nurse, &a, LIFT_SAMPLE_S).await;
        assert_eq!(b.phase(), Phase::Lift, "the lift ended too soon to test");
        let moved = a
            .rod_lengths_m
            .iter()
            .zip(&b.rod_lengths_m)
            .map(|(x, y)| (x - y).abs())
            .fold((a.lift_m - b.lift_m).abs(), f64::max);
        assert!(moved > 1e-4, "nothing moved during the lift: {moved}");

        let stop = other
            .control
            .emergency_stop(req(
                &reviewer,
                EmergencyStopRequest {
                    reason: "the sling strap slipped".into(),
                },
            ))
            .await
            .expect("EmergencyStop")
            .into_inner();
        assert_eq!(stop.phase(), Phase::EmergencyStopped);
        let first = other.state(&reviewer).await;
        let second = other.state_after(&reviewer, &first, STOPPED_SAMPLE_S).await;
        for s in [&first, &second] {
            assert_eq!(s.phase(), Phase::EmergencyStopped);
            assert_eq!(s.fault_code, "emergency_stop");
            assert!(s.person_in_sling);
        }
        assert!(second.robot_time_s > first.robot_time_s);
        for (i, (x, y)) in first
            .rod_lengths_m
            .iter()
            .zip(&second.rod_lengths_m)
            .enumerate()
        {
            assert!((x - y).abs() < 1e-4, "rod {} moved from {x} to {y}", i + 1);
        }
        // The other axes brake at their acceleration limit: the lift within its braking distance
        // (20 mm/s at 100 mm/s²: 2 mm), then it stays put.
        assert!((first.lift_m - second.lift_m).abs() < 2.5e-3);
        let third = other.state(&reviewer).await;
        let fourth = other.state_after(&reviewer, &third, STOPPED_SAMPLE_S).await;
        for (what, x, y) in [
            ("lift", third.lift_m, fourth.lift_m),
            ("slide", third.slide_m, fourth.slide_m),
            ("chassis", third.chassis_m, fourth.chassis_m),
        ] {
            assert!((x - y).abs() < 1e-4, "the {what} moved from {x} to {y}");
        }
        // A motion command cannot undo it; the lease holder must release it deliberately.
        let resume = api.control.resume(req(&nurse, lease(&lease_id))).await;
        assert_status(resume, Code::FailedPrecondition, "emergency_stopped");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_refused_naming_the_field_and_the_limit() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse-ann");
    let engineer = server.token("engineer", "eng-bo");
    bounded(async {
        let mut api = Api::new(&server).await;
        let short = api
            .records
            .create_patient(req(
                &nurse,
                CreatePatientRequest {
                    ward_code: "W3-12".into(),
                    height_mm: 1400.0,
                    weight_kg: 70.0,
                },
            ))
            .await;
        assert_status(short, Code::InvalidArgument, "height_mm");
        let named = api
            .records
            .create_patient(req(
                &nurse,
                CreatePatientRequest {
                    ward_code: "Jane Doe".into(),
                    height_mm: 1700.0,
                    weight_kg: 70.0,
                },
            ))
            .await;
        assert_status(named, Code::InvalidArgument, "ward_code");
        let survey = api
            .records
            .submit_survey(req(
                &nurse,
                SubmitSurveyRequest {
                    transfer_id: 1,
                    starting: "good".into(),
                    lifting: "great".into(),
                    steady: "good".into(),
                    lowering: "good".into(),
                    overall: "good".into(),
                    comment: String::new(),
                },
            ))
            .await;
        assert_status(
            survey,
            Code::InvalidArgument,
            "lifting: `great` is not a level",
        );
        let missing = api
            .records
            .get_transfer(req(&nurse, GetTransferRequest { transfer_id: 999 }))
            .await;
        assert_status(missing, Code::NotFound, "transfer 999 does not exist");
        let melt = api
            .sim
            .inject_fault(req(
                &engineer,
                InjectFaultRequest {
                    spec: "melt@1".into(),
                },
            ))
            .await;
        assert_status(melt, Code::InvalidArgument, "unknown kind `melt`");
        let stall = api
            .sim
            .inject_fault(req(
                &engineer,
                InjectFaultRequest {
                    spec: "rod-stall:2@1000".into(),
                },
            ))
            .await
            .expect("a good fault spec")
            .into_inner();
        assert!(stall.at_robot_time_s >= 1000.0);
        let fast = api
            .sim
            .set_speed(req(
                &engineer,
                SetSpeedRequest {
                    factor: 5000.0,
                    as_fast_as_possible: false,
                },
            ))
            .await;
        assert_status(fast, Code::InvalidArgument, "factor");
        let page = api
            .records
            .list_transfers(req(
                &nurse,
                ListTransfersRequest {
                    limit: 10_000,
                    ..Default::default()
                },
            ))
            .await;
        assert_status(page, Code::InvalidArgument, "limit");

        let patient = api.create_patient(&nurse).await;
        let lease_id = api.acquire(&nurse).await;
        let mut start = StartTransferRequest {
            lease_id: lease_id.clone(),
            patient_id: patient,
            from: Some(Surface::default()),
            to: surface(SurfaceKind::Bed),
            distance_m: None,
        };
        let kindless = api.control.start_transfer(req(&nurse, start.clone())).await;
        assert_status(kindless, Code::InvalidArgument, "from.kind");
        start.from = Some(Surface {
            kind: SurfaceKind::Chair.into(),
            seat_height_mm: Some(900.0),
        });
        let high = api.control.start_transfer(req(&nurse, start.clone())).await;
        assert_status(high, Code::InvalidArgument, "from.seat_height_mm");
        start.from = surface(SurfaceKind::Chair);
        start.distance_m = Some(-1.0);
        let backwards = api.control.start_transfer(req(&nurse, start.clone())).await;
        assert_status(backwards, Code::InvalidArgument, "distance_m");
        start.distance_m = None;
        start.lease_id = "lease_forged".into();
        let forged = api.control.start_transfer(req(&nurse, start)).await;
        assert_status(forged, Code::FailedPrecondition, "held by nurse-ann");
        let early = api
            .control
            .confirm_sling(req(&nurse, lease(&lease_id)))
            .await;
        assert_status(
            early,
            Code::FailedPrecondition,
            "confirm_sling refused while idle",
        );
        assert_eq!(api.state(&nurse).await.phase(), Phase::Idle);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kinematics_answers_like_the_command_line_tools() {
    let server = TestServer::start();
    let reviewer = server.token("reviewer", "rev-cy");
    bounded(async {
        let mut api = Api::new(&server).await;
        let home = api
            .kin
            .pose(req(
                &reviewer,
                PoseRequest {
                    x_m: 0.0,
                    z_m: 0.46,
                    pitch_deg: 0.0,
                    yaw_deg: 0.0,
                    payload_kg: 70.0,
                },
            ))
            .await
            .expect("Pose")
            .into_inner();
        assert!(home.within_limits && !home.singular, "{home:?}");
        assert!(home.condition_number >= 1.0);
        assert_eq!(home.rod_lengths_m.len(), 4);
        assert_eq!(home.rod_forces_n.len(), 4);
        let far = api
            .kin
            .pose(req(
                &reviewer,
                PoseRequest {
                    x_m: 0.0,
                    z_m: 0.75,
                    pitch_deg: 30.0,
                    ..Default::default()
                },
            ))
            .await
            .expect("Pose")
            .into_inner();
        assert!(!far.within_limits && !far.violations.is_empty());
        let bent = api
            .kin
            .pose(req(
                &reviewer,
                PoseRequest {
                    pitch_deg: 95.0,
                    ..Default::default()
                },
            ))
            .await;
        assert_status(bent, Code::InvalidArgument, "pitch_deg");

        let fk = api
            .kin
            .forward_kinematics(req(
                &reviewer,
                ForwardKinematicsRequest {
                    rod_lengths_m: home.rod_lengths_m.clone(),
                    guess: None,
                },
            ))
            .await
            .expect("ForwardKinematics")
            .into_inner();
        assert!(
            fk.x_m.abs() < 1e-6 && (fk.z_m - 0.46).abs() < 1e-6,
            "{fk:?}"
        );
        let three = api
            .kin
            .forward_kinematics(req(
                &reviewer,
                ForwardKinematicsRequest {
                    rod_lengths_m: home.rod_lengths_m[..3].to_vec(),
                    guess: None,
                },
            ))
            .await;
        assert_status(three, Code::InvalidArgument, "rod_lengths_m: 4 rod lengths");

        let ws = api
            .kin
            .workspace(req(&reviewer, WorkspaceRequest { step_mm: 40.0 }))
            .await
            .expect("Workspace")
            .into_inner();
        assert!(
            ws.volume_m3 > 0.0 && ws.cylinder_diameter_mm > 0.0,
            "{ws:?}"
        );
        let report: serde_json::Value =
            serde_json::from_str(&ws.report_json).expect("the report is JSON");
        assert_eq!(report["step_mm"], 40.0);
        assert_eq!(report["system"]["covers_all"], ws.system_covers_all);
        let fine = api
            .kin
            .workspace(req(&reviewer, WorkspaceRequest { step_mm: 0.5 }))
            .await;
        assert_status(fine, Code::InvalidArgument, "step_mm");

        let plan = api
            .plan(
                &reviewer,
                PlanTransferRequest {
                    patient_id: 0,
                    height_mm: 1700.0,
                    weight_kg: 70.0,
                    from: surface(SurfaceKind::Chair),
                    to: surface(SurfaceKind::Bed),
                    distance_m: Some(2.0),
                },
            )
            .await;
        assert!(plan.feasible, "{}", plan.reason);
        let names: Vec<&str> = plan.stages.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["approach", "lift", "steady_transport", "lower"]);
        let total: f64 = plan.stages.iter().map(|s| s.duration_s).sum();
        assert!((total - plan.duration_s).abs() < 1e-6);
        let heavy = api
            .kin
            .plan_transfer(req(
                &reviewer,
                PlanTransferRequest {
                    height_mm: 1700.0,
                    weight_kg: 200.0,
                    from: surface(SurfaceKind::Chair),
                    to: surface(SurfaceKind::Bed),
                    ..Default::default()
                },
            ))
            .await;
        assert_status(heavy, Code::InvalidArgument, "weight_kg");
        let nobody = api
            .kin
            .plan_transfer(req(
                &reviewer,
                PlanTransferRequest {
                    patient_id: 77,
                    from: surface(SurfaceKind::Chair),
                    to: surface(SurfaceKind::Bed),
                    ..Default::default()
                },
            ))
            .await;
        assert_status(nobody, Code::NotFound, "patient 77");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn state_and_telemetry_stream_at_the_rate_asked_for() {
    let server = TestServer::start();
    let reviewer = server.token("reviewer", "rev-cy");
    let engineer = server.token("engineer", "eng-bo");
    bounded(async {
        let mut api = Api::new(&server).await;
        let mut states = api
            .control
            .stream_state(req(&reviewer, StreamStateRequest { rate_hz: 20.0 }))
            .await
            .expect("StreamState")
            .into_inner();
        let started = Instant::now();
        let mut times = Vec::new();
        while times.len() < 11 {
            let s = states
                .message()
                .await
                .expect("a state")
                .expect("the stream goes on");
            // No fleet configured: no sync status (tests/tests/fleet.rs has one).
            assert_eq!(s.fleet_sync, None);
            times.push(s.robot_time_s);
        }
        let took = started.elapsed();
        // Ten intervals at 20 Hz: half a second (the first state comes at once). Paced, not
        // flooded: a lower bound, which a slow machine cannot break; how promptly states come
        // is a figure for the benches, and a stream that stops is caught by `bounded`.
        assert!(took >= Duration::from_millis(400), "{took:?}");
        assert!(times.windows(2).all(|w| w[1] > w[0]), "{times:?}");
        drop(states);
        let refused = api
            .control
            .stream_state(req(&reviewer, StreamStateRequest { rate_hz: -5.0 }))
            .await;
        assert_status(refused.map(|_| ()), Code::InvalidArgument, "rate_hz");

        let mut samples = api
            .telemetry
            .stream_telemetry(req(
                &engineer,
                StreamTelemetryRequest {
                    rate_hz: 10.0,
                    include_pressure_maps: true,
                },
            ))
            .await
            .expect("StreamTelemetry")
            .into_inner();
        let mut plain = Vec::new();
        let mut maps = 0;
        while plain.len() < 6 {
            let s = samples
                .message()
                .await
                .expect("a sample")
                .expect("the stream goes on");
            match &s.pressure_map {
                Some(m) => {
                    assert_eq!(m.kpa.len(), (m.rows * m.cols) as usize);
                    assert!(m.rows > 0 && m.cols > 0);
                    maps += 1;
                }
                None => {
                    assert_eq!(s.rod_lengths_m.len(), 4);
                    assert_eq!(s.phase, "idle");
                    plain.push(s.robot_time_s);
                }
            }
        }
        // At most 10 samples per second of robot time; tactile frames come in between.
        assert!(
            plain.windows(2).all(|w| w[1] - w[0] >= 0.1 - 1e-6),
            "{plain:?}"
        );
        assert!(maps > 0, "no tactile frame arrived");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_graceful_shutdown_ends_open_streams_instead_of_waiting_on_them() {
    let mut server = TestServer::start();
    let engineer = server.token("engineer", "eng-bo");
    let mut api = Api::new(&server).await;
    let mut states = api
        .control
        .stream_state(req(&engineer, StreamStateRequest { rate_hz: 1.0 }))
        .await
        .expect("StreamState")
        .into_inner();
    let mut samples = api
        .telemetry
        .stream_telemetry(req(&engineer, StreamTelemetryRequest::default()))
        .await
        .expect("StreamTelemetry")
        .into_inner();
    states.message().await.expect("a state").expect("one state");
    samples
        .message()
        .await
        .expect("a sample")
        .expect("one sample");

    let clean = tokio::time::timeout(
        Duration::from_secs(20),
        tokio::task::spawn_blocking(move || server.terminate()),
    )
    .await
    .expect("the server stopped within 20 s with streams open")
    .expect("the waiting thread");
    assert!(clean, "the server did not exit cleanly");
    bounded(async {
        for ended in [
            states.message().await.map(|m| m.map(|_| ())),
            async {
                // Samples already on the way may come first.
                loop {
                    match samples.message().await {
                        Ok(Some(_)) => continue,
                        other => return other.map(|m| m.map(|_| ())),
                    }
                }
            }
            .await,
        ] {
            match ended {
                Ok(None) => {}
                Err(s) => assert!(
                    matches!(
                        s.code(),
                        Code::Unavailable | Code::Cancelled | Code::Unknown
                    ),
                    "{s:?}"
                ),
                Ok(Some(())) => unreachable!(),
            }
        }
    })
    .await;
}
