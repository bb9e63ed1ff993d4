//! A refusal says what would work, end to end: a tall patient from or onto a bed raised to
//! 700 mm is refused, and the verdict over REST and over gRPC carries the highest bed height the
//! planner can serve, which then plans; a start refused for the same reason says it too.

use nursebot_server::proto::kinematics_client::KinematicsClient;
use nursebot_server::proto::{PlanTransferRequest, Surface, SurfaceKind};
use nursebot_tests::TestServer;
use nursebot_tests::rest::Client;
use serde_json::{Value, json};

fn post(server: &TestServer, token: &str, path: &str, body: Value) -> (u16, Value) {
    let r = Client::new(server).post(path, token, &body);
    (r.status, r.json())
}

fn plan_body(from_mm: f64, to_mm: f64) -> Value {
    json!({
        "height_mm": 1700,
        "weight_kg": 70,
        "from": {"kind": "bed", "seat_height_mm": from_mm},
        "to": {"kind": "chair", "seat_height_mm": to_mm},
    })
}

#[test]
fn rest_refusal_carries_the_highest_seat_height_that_plans() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "Ward 3 tablet");
    let (status, verdict) = post(
        &server,
        &nurse,
        "/api/v1/robot/plan",
        plan_body(700.0, 450.0),
    );
    assert_eq!(status, 200, "{verdict}");
    assert_eq!(verdict["feasible"], false, "{verdict}");
    let advice = &verdict["seat_advice"];
    assert_eq!(advice["surface"], "from", "{verdict}");
    assert_eq!(advice["kind"], "bed");
    assert_eq!(advice["bound"], "highest");
    assert_eq!(advice["refused_mm"], 700.0);
    let seat = advice["seat_mm"].as_f64().expect("a seat height");
    assert!(seat < 700.0, "{advice}");
    let message = advice["message"].as_str().unwrap();
    assert!(message.contains(&format!("{seat:.0} mm")), "{message}");
    // The advice is a seat height that plans.
    let (_, again) = post(
        &server,
        &nurse,
        "/api/v1/robot/plan",
        plan_body(seat, 450.0),
    );
    assert_eq!(again["feasible"], true, "{again}");
    assert!(again.get("seat_advice").is_none(), "{again}");

    // A start refused for the seat height says the same.
    let (_, patient) = post(
        &server,
        &nurse,
        "/api/v1/patients",
        json!({"ward_code": "W3-17", "height_mm": 1700, "weight_kg": 70}),
    );
    let (status, lease) = post(
        &server,
        &nurse,
        "/api/v1/robot/lease",
        json!({"holder": "Ward 3 tablet"}),
    );
    assert_eq!(status, 200, "{lease}");
    let mut body = plan_body(700.0, 450.0);
    body["patient_id"] = patient["id"].clone();
    body["lease_id"] = lease["lease_id"].clone();
    body.as_object_mut().unwrap().remove("height_mm");
    body.as_object_mut().unwrap().remove("weight_kg");
    let (status, refused) = post(&server, &nurse, "/api/v1/robot/transfers", body);
    assert_eq!(status, 409, "{refused}");
    let text = refused.to_string();
    assert!(text.contains(&format!("{seat:.0} mm")), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_refusal_carries_the_highest_seat_height_that_plans() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "Ward 3 tablet");
    let channel = tonic::transport::Endpoint::from_shared(server.grpc_url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut kin = KinematicsClient::new(channel);
    let plan = |to_mm: f64| {
        let mut r = tonic::Request::new(PlanTransferRequest {
            height_mm: 1700.0,
            weight_kg: 70.0,
            from: Some(Surface {
                kind: SurfaceKind::Chair.into(),
                seat_height_mm: Some(450.0),
            }),
            to: Some(Surface {
                kind: SurfaceKind::Bed.into(),
                seat_height_mm: Some(to_mm),
            }),
            ..Default::default()
        });
        r.metadata_mut()
            .insert("authorization", format!("Bearer {nurse}").parse().unwrap());
        r
    };
    let reply = kin.plan_transfer(plan(700.0)).await.unwrap().into_inner();
    assert!(!reply.feasible);
    let advice = reply.seat_advice.expect("the refusal says what would work");
    assert_eq!(advice.surface, "to");
    assert_eq!(advice.kind, i32::from(SurfaceKind::Bed));
    assert!(advice.highest);
    assert_eq!(advice.refused_mm, 700.0);
    assert!(advice.seat_mm < 700.0);
    assert!(
        advice.message.contains("lowered onto"),
        "{}",
        advice.message
    );
    let ok = kin
        .plan_transfer(plan(advice.seat_mm))
        .await
        .unwrap()
        .into_inner();
    assert!(ok.feasible, "{}", ok.reason);
    assert!(ok.seat_advice.is_none());
}
