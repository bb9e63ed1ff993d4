//! The REST API end to end, against the real `nursebot serve` on free loopback ports with a fresh
//! database: patients and bad input, a transfer run at speed 1 (lease, start, pause, resume,
//! abort) read back with its telemetry, surveys and the comfort report, the role matrix on every
//! route, the emergency stop, health, metrics and the OpenAPI document, the event stream, and
//! token guessing.

use nursebot_server::auth::Role;
use nursebot_server::rest::rest_role_matrix;
use nursebot_tests::rest::{Client, EventStream, Heartbeat, Reply};
use nursebot_tests::{TestServer, wait_for};
use serde_json::{Value, json};
use std::io::{Read, Write};
use std::net::{IpAddr, Ipv4Addr, SocketAddr, TcpStream};
use std::time::Duration;

/// A TCP connection to the server from a chosen loopback address (each its own client for the
/// token-failure limit).
fn connect_from(src: IpAddr, dst: SocketAddr) -> TcpStream {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .build()
        .unwrap();
    rt.block_on(async {
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.bind(SocketAddr::new(src, 0)).unwrap();
        let stream = socket.connect(dst).await.unwrap();
        let stream = stream.into_std().unwrap();
        stream.set_nonblocking(false).unwrap();
        stream
    })
}

/// A raw HTTP/1.1 request from `src`, read to the end.
fn raw(src: IpAddr, dst: SocketAddr, method: &str, path: &str, headers: &[(&str, &str)]) -> Reply {
    let mut s = connect_from(src, dst);
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut req = format!("{method} {path} HTTP/1.1\r\nHost: {dst}\r\nConnection: close\r\n");
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    if method != "GET" {
        req.push_str("Content-Type: application/json\r\nContent-Length: 2\r\n\r\n{}");
    } else {
        req.push_str("\r\n");
    }
    s.write_all(req.as_bytes()).unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let (head, body) = out.split_once("\r\n\r\n").unwrap_or((&out, ""));
    let mut lines = head.lines();
    let status = lines
        .next()
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let headers = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect();
    Reply {
        status,
        headers,
        text: body.to_string(),
    }
}

fn loopback(n: u8) -> IpAddr {
    IpAddr::V4(Ipv4Addr::new(127, 0, 0, n))
}

/// How long, in robot time, the aborted transfer moves before each of its commands.
const MOVING_FOR_S: f64 = 0.3;

/// A transfer run at speed 1 over REST: lease, start, pause, resume, abort. Returns the
/// transfer's and the patient's ids.
fn run_aborted_transfer(server: &TestServer, c: &Client, nurse: &str) -> (i64, i64) {
    let patient = c.create_patient(nurse);
    let r = c.post("/api/v1/robot/lease", nurse, &json!({"holder": "nurse A"}));
    assert_eq!(r.status, 200, "{}", r.text);
    let lease = r.json()["lease_id"].as_str().unwrap().to_string();
    // The holder shown is the token's user, never the text sent.
    let me = c.get("/api/v1/me", nurse).json();
    assert_eq!(r.json()["holder"], me["name"]);
    assert_ne!(r.json()["holder"], "nurse A");

    let start = |lease_id: &str| {
        c.post(
            "/api/v1/robot/transfers",
            nurse,
            &json!({"lease_id": lease_id, "patient_id": patient,
                    "from": {"kind": "bed"}, "to": {"kind": "wheelchair", "seat_height_mm": 480}}),
        )
    };
    let r = start("lease_wrong");
    assert_eq!(r.status, 409, "{}", r.text);
    assert_eq!(r.json()["error"]["code"], "no_lease");

    let r = start(&lease);
    assert_eq!(r.status, 201, "{}", r.text);
    let started = r.json();
    let transfer = started["transfer_id"].as_i64().unwrap();
    assert_eq!(started["phase"], "approach");
    assert!(started["planned_duration_s"].as_f64().unwrap() > 1.0);
    let heartbeat = Heartbeat::start(server, nurse, &lease);

    // The state may lag the command's answer by a tick.
    let r = wait_for(Duration::from_secs(15), "approach in the state", || {
        let r = c.get("/api/v1/robot/state", nurse);
        (r.json()["phase"] == "approach").then_some(r)
    });
    let state = r.json();
    assert_eq!(state["transfer_id"], transfer);
    assert_eq!(state["lease"]["holder"], me["name"]);
    assert!(
        !r.text.contains(&lease),
        "the state must not show the lease id"
    );

    let cmd = |name: &str| {
        let r = c.post(
            &format!("/api/v1/robot/{name}"),
            nurse,
            &json!({ "lease_id": lease }),
        );
        assert_eq!(r.status, 200, "{name}: {}", r.text);
        r.json()
    };
    // Some motion (and its telemetry) before each command: robot time moves on in approach.
    let moved_on = |what: &str| {
        let robot_time = || c.get("/api/v1/robot/state", nurse).json()["robot_time_s"].as_f64();
        let from = robot_time().expect("robot_time_s in the state");
        wait_for(Duration::from_secs(15), what, || {
            robot_time().filter(|t| *t >= from + MOVING_FOR_S)
        });
    };
    moved_on("some approach before the pause");
    cmd("pause");
    wait_for(Duration::from_secs(5), "paused", || {
        (c.phase(nurse) == "paused").then_some(())
    });
    cmd("resume");
    wait_for(Duration::from_secs(5), "approach again", || {
        (c.phase(nurse) == "approach").then_some(())
    });
    moved_on("some approach again before the abort");
    cmd("abort");
    wait_for(Duration::from_secs(15), "aborted", || {
        (c.phase(nurse) == "aborted").then_some(())
    });
    drop(heartbeat);
    (transfer, patient)
}

#[test]
fn patients_are_stored_listed_and_changed_and_bad_input_names_the_field() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let nurse = server.token("nurse", "nurse-1");
    let reviewer = server.token("reviewer", "rev-1");

    let r = c.post(
        "/api/v1/patients",
        &nurse,
        &json!({"ward_code": "W3-12", "height_mm": 1650, "weight_kg": 62.5}),
    );
    assert_eq!(r.status, 201, "{}", r.text);
    let p = r.json();
    let id = p["id"].as_i64().unwrap();
    assert_eq!(
        r.header("location"),
        Some(format!("/api/v1/patients/{id}").as_str())
    );
    assert_eq!(p["ward_code"], "W3-12");
    assert_eq!(p["weight_kg"], 62.5);

    let list = c.get("/api/v1/patients", &reviewer).json();
    assert_eq!(list["patients"].as_array().unwrap().len(), 1);
    assert_eq!(list["patients"][0]["id"], id);
    let other = c.get("/api/v1/patients?ward_code=W9", &nurse).json();
    assert_eq!(other["patients"], json!([]));
    let same = c.get("/api/v1/patients?ward_code=W3-12", &nurse).json();
    assert_eq!(same["patients"][0]["id"], id);

    let got = c.get(&format!("/api/v1/patients/{id}"), &nurse);
    assert_eq!(got.status, 200);
    assert_eq!(got.json()["height_mm"], 1650.0);

    let r = c.put(
        &format!("/api/v1/patients/{id}"),
        &nurse,
        &json!({"ward_code": "W3-14", "height_mm": 1700, "weight_kg": 70}),
    );
    assert_eq!(r.status, 200, "{}", r.text);
    assert_eq!(r.json()["weight_kg"], 70.0);
    let stored = c.get(&format!("/api/v1/patients/{id}"), &nurse).json();
    assert_eq!(stored["ward_code"], "W3-14");

    // Out of range: 400 naming the field and the limit.
    for (method, path) in [
        ("POST", "/api/v1/patients".to_string()),
        ("PUT", format!("/api/v1/patients/{id}")),
    ] {
        let r = c.request(
            method,
            &path,
            Some(&nurse),
            Some(r#"{"ward_code": "W3-14", "height_mm": 9000, "weight_kg": 70}"#),
        );
        assert_eq!(r.status, 400, "{method}: {}", r.text);
        assert_eq!(r.field(), "height_mm");
        let m = r.json()["error"]["message"].as_str().unwrap().to_string();
        assert!(
            m.contains("height_mm") && m.contains("mm") && m.contains("must be"),
            "{m}"
        );
    }
    let r = c.post(
        "/api/v1/patients",
        &nurse,
        &json!({"ward_code": "W3", "height_mm": 1650, "weight_kg": 900}),
    );
    assert_eq!(
        (r.status, r.field().as_str()),
        (400, "weight_kg"),
        "{}",
        r.text
    );

    // Malformed JSON: 400 with a JSON body.
    let r = c.request(
        "PUT",
        &format!("/api/v1/patients/{id}"),
        Some(&nurse),
        Some(r#"{"ward_code": "W3-14", "height_mm": "#),
    );
    assert_eq!(r.status, 400, "{}", r.text);
    assert_eq!(r.json()["error"]["code"], "malformed_json");
    assert_eq!(r.header("content-type"), Some("application/json"));

    // Wrong type, missing and unknown fields, a name for a ward code.
    let cases = [
        (
            json!({"ward_code": "W3", "height_mm": "tall", "weight_kg": 70}),
            "height_mm",
        ),
        (json!({"ward_code": "W3", "height_mm": 1650}), "weight_kg"),
        (
            json!({"ward_code": "W3", "height_mm": 1650, "weight_kg": 70, "name": "Jane"}),
            "name",
        ),
        (
            json!({"ward_code": "Jane Doe", "height_mm": 1650, "weight_kg": 70}),
            "ward_code",
        ),
        (
            json!({"ward_code": 12, "height_mm": 1650, "weight_kg": 70}),
            "ward_code",
        ),
        (json!([1, 2]), "body"),
    ];
    for (body, field) in &cases {
        for (method, path) in [
            ("POST", "/api/v1/patients".to_string()),
            ("PUT", format!("/api/v1/patients/{id}")),
        ] {
            let r = c.request(method, &path, Some(&nurse), Some(&body.to_string()));
            assert_eq!(r.status, 400, "{method} {body}: {}", r.text);
            assert_eq!(&r.field(), field, "{method} {body}: {}", r.text);
        }
    }
    let r = c.request("POST", "/api/v1/patients", Some(&nurse), Some("[1"));
    assert_eq!(r.status, 400);
    assert_eq!(r.json()["error"]["code"], "malformed_json");

    // Unknown ids: 404; ids that are not ids: 400 naming `id`.
    let r = c.get("/api/v1/patients/999", &nurse);
    assert_eq!(r.status, 404, "{}", r.text);
    assert_eq!(r.json()["error"]["code"], "not_found");
    let r = c.put(
        "/api/v1/patients/999",
        &nurse,
        &json!({"ward_code": "W3", "height_mm": 1650, "weight_kg": 70}),
    );
    assert_eq!(r.status, 404, "{}", r.text);
    let r = c.get("/api/v1/patients/abc", &nurse);
    assert_eq!((r.status, r.field().as_str()), (400, "id"));
    let r = c.get("/api/v1/patients?ward=W3", &nurse);
    assert_eq!((r.status, r.field().as_str()), (400, "ward"));

    // Nothing stored changed, and no bad request stored anything.
    let after = c.get(&format!("/api/v1/patients/{id}"), &nurse).json();
    assert_eq!(after, stored);
    let list = c.get("/api/v1/patients", &nurse).json();
    assert_eq!(list["patients"].as_array().unwrap().len(), 1);
}

#[test]
fn a_transfer_run_over_rest_is_listed_with_its_phases_and_telemetry() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let nurse = server.token("nurse", "nurse-1");
    let engineer = server.token("engineer", "eng-1");
    let (transfer, patient) = run_aborted_transfer(&server, &c, &nurse);

    let list = wait_for(Duration::from_secs(5), "the aborted outcome", || {
        let l = c
            .get(&format!("/api/v1/transfers?patient_id={patient}"), &nurse)
            .json();
        (l["transfers"][0]["outcome"] == "aborted").then_some(l)
    });
    assert_eq!(list["total"], 1);
    assert_eq!(list["transfers"][0]["id"], transfer);
    assert_eq!(list["limit"], 50);
    assert_eq!(list["offset"], 0);
    let none = c
        .get("/api/v1/transfers?outcome=completed&limit=10", &nurse)
        .json();
    assert_eq!(none["total"], 0);
    let r = c.get("/api/v1/transfers?outcome=exploded", &nurse);
    assert_eq!((r.status, r.field().as_str()), (400, "outcome"));
    let r = c.get("/api/v1/transfers?since=yesterday", &nurse);
    assert_eq!((r.status, r.field().as_str()), (400, "since"));
    let r = c.get("/api/v1/transfers?limit=100000", &nurse);
    assert_eq!((r.status, r.field().as_str()), (400, "limit"));

    let detail = c.get(&format!("/api/v1/transfers/{transfer}"), &nurse);
    assert_eq!(detail.status, 200, "{}", detail.text);
    let detail = detail.json();
    let phases: Vec<&str> = detail["phases"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|p| p["phase"].as_str())
        .collect();
    for p in ["approach", "paused", "aborted"] {
        assert!(phases.contains(&p), "{p} missing from {phases:?}");
    }
    assert_eq!(detail["outcome"], "aborted");
    assert!(detail["survey"].is_null());
    assert!(detail["faults"].is_array() && detail["stages"].is_array());
    assert_eq!(c.get("/api/v1/transfers/999", &nurse).status, 404);

    let rows = wait_for(Duration::from_secs(5), "stored telemetry", || {
        let t = c.get(&format!("/api/v1/transfers/{transfer}/telemetry"), &nurse);
        assert_eq!(t.status, 200, "{}", t.text);
        let rows = t.json()["rows"].as_array().cloned().unwrap_or_default();
        (rows.len() > 10).then_some(rows)
    });
    assert!(rows[0]["tick"].is_i64());
    assert_eq!(rows[0]["rod_lengths_m"].as_array().unwrap().len(), 4);
    let ticks: Vec<i64> = rows.iter().map(|r| r["tick"].as_i64().unwrap()).collect();
    assert!(ticks.windows(2).all(|w| w[0] < w[1]));

    let csv = c.get(
        &format!("/api/v1/transfers/{transfer}/telemetry.csv"),
        &engineer,
    );
    assert_eq!(csv.status, 200, "{}", csv.text);
    assert!(csv.header("content-type").unwrap().starts_with("text/csv"));
    let lines: Vec<&str> = csv.text.lines().collect();
    assert!(
        lines[0].starts_with("tick,robot_time_s,phase,stage,rod1_m"),
        "{}",
        lines[0]
    );
    assert!(
        lines.len() > rows.len(),
        "{} lines, {} rows",
        lines.len(),
        rows.len()
    );
    let columns = lines[0].split(',').count();
    assert!(lines[1..].iter().all(|l| l.split(',').count() == columns));
    assert_eq!(
        c.get("/api/v1/transfers/999/telemetry.csv", &nurse).status,
        404
    );
}

#[test]
fn a_survey_is_refused_with_an_unknown_level_stored_once_and_counted() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let nurse = server.token("nurse", "nurse-1");
    let reviewer = server.token("reviewer", "rev-1");
    let (transfer, patient) = run_aborted_transfer(&server, &c, &nurse);
    wait_for(Duration::from_secs(5), "the aborted outcome", || {
        let d = c
            .get(&format!("/api/v1/transfers/{transfer}"), &nurse)
            .json();
        (d["outcome"] == "aborted").then_some(())
    });
    let path = format!("/api/v1/transfers/{transfer}/survey");
    let good = json!({"starting": "good", "lifting": "acceptable", "steady": "comfortable",
                      "lowering": "good", "overall": "good", "comment": "=cold, but fine"});

    let mut bad = good.clone();
    bad["lifting"] = json!("ecstatic");
    let r = c.post(&path, &nurse, &bad);
    assert_eq!(
        (r.status, r.field().as_str()),
        (400, "lifting"),
        "{}",
        r.text
    );
    assert!(
        r.text.contains("comfortable"),
        "the message lists the levels: {}",
        r.text
    );
    let mut bad = good.clone();
    bad["starting"] = json!(3);
    assert_eq!(c.post(&path, &nurse, &bad).field(), "starting");
    let mut bad = good.clone();
    bad.as_object_mut().unwrap().remove("overall");
    assert_eq!(c.post(&path, &nurse, &bad).field(), "overall");
    let mut bad = good.clone();
    bad["transport"] = json!("good");
    assert_eq!(c.post(&path, &nurse, &bad).field(), "transport");
    assert_eq!(
        c.get(&path, &reviewer).status,
        404,
        "bad surveys stored nothing"
    );
    assert_eq!(
        c.post("/api/v1/transfers/999/survey", &nurse, &good).status,
        404
    );

    let r = c.post(&path, &nurse, &good);
    assert_eq!(r.status, 201, "{}", r.text);
    assert_eq!(r.json()["lifting"], "acceptable");
    let r = c.post(&path, &nurse, &good);
    assert_eq!(r.status, 409, "{}", r.text);
    assert_eq!(r.json()["error"]["code"], "conflict");

    let stored = c.get(&path, &reviewer);
    assert_eq!(stored.status, 200);
    assert_eq!(stored.json()["comment"], "=cold, but fine");
    let detail = c
        .get(&format!("/api/v1/transfers/{transfer}"), &reviewer)
        .json();
    assert_eq!(detail["survey"]["overall"], "good");

    let report = c
        .get(
            &format!("/api/v1/reports/comfort?patient_id={patient}"),
            &reviewer,
        )
        .json();
    assert_eq!(report["surveys"], 1, "{report}");
    let stage = |name: &str| {
        report["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["stage"] == name)
            .cloned()
            .unwrap()
    };
    assert_eq!(stage("lifting")["acceptable"], 1);
    assert_eq!(stage("lifting")["good_or_comfortable_share"], 0.0);
    assert_eq!(stage("steady")["comfortable"], 1);
    assert_eq!(stage("overall")["good_or_comfortable_share"], 1.0);
    let empty = c
        .get(
            &format!("/api/v1/reports/comfort?patient_id={}", patient + 1),
            &reviewer,
        )
        .json();
    assert_eq!(empty["surveys"], 0);

    let csv = c.get("/api/v1/surveys.csv?outcome=aborted", &reviewer);
    assert_eq!(csv.status, 200, "{}", csv.text);
    let lines: Vec<&str> = csv.text.lines().collect();
    assert_eq!(lines.len(), 2, "{}", csv.text);
    assert!(lines[0].starts_with("transfer_id,"));
    assert!(lines[1].starts_with(&format!("{transfer},")));
    // A comma is quoted; a leading `=` cannot become a spreadsheet formula.
    assert!(lines[1].contains("\"'=cold, but fine\""), "{}", lines[1]);
}

#[test]
fn every_route_refuses_roles_outside_the_matrix_and_missing_tokens() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let tokens: Vec<(Role, String)> = Role::ALL
        .into_iter()
        .map(|r| (r, server.token(r.name(), &format!("{}-1", r.name()))))
        .collect();
    let matrix = rest_role_matrix();
    assert!(matrix.len() >= 27, "{} routes", matrix.len());
    let mut unauthenticated = 0u32;
    for (method, template, allowed) in &matrix {
        let path = template.replace("{id}", "1");
        for (role, token) in &tokens {
            let body = (*method != "GET").then_some("{}");
            let is_stream = path.ends_with("/events");
            if allowed.contains(role) {
                if is_stream {
                    // Only the headers: the stream does not end.
                    let mut s = connect_from(loopback(1), server.http);
                    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
                    write!(
                        s,
                        "GET {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n\r\n"
                    )
                    .unwrap();
                    let mut buf = [0u8; 64];
                    let n = s.read(&mut buf).unwrap();
                    let head = String::from_utf8_lossy(&buf[..n]).to_string();
                    assert!(head.starts_with("HTTP/1.1 200"), "{role:?} {path}: {head}");
                    continue;
                }
                let r = c.request(method, &path, Some(token), body);
                assert!(
                    r.status != 401 && r.status != 403,
                    "{role:?} may {method} {path}: {} {}",
                    r.status,
                    r.text
                );
            } else {
                let r = c.request(method, &path, Some(token), body);
                assert_eq!(r.status, 403, "{role:?} {method} {path}: {}", r.text);
                assert_eq!(r.json()["error"]["code"], "forbidden");
            }
        }
        // Without a token (each source address stays under the failure limit).
        let src = loopback(2 + (unauthenticated / 5) as u8);
        unauthenticated += 1;
        let r = raw(src, server.http, method, &path, &[]);
        assert_eq!(r.status, 401, "{method} {path} without a token: {}", r.text);
        assert_eq!(r.header("www-authenticate"), Some("Bearer"));
        assert_eq!(
            serde_json::from_str::<Value>(&r.text).unwrap()["error"]["code"],
            "unauthenticated"
        );
        let r = raw(
            loopback(200),
            server.http,
            method,
            &path,
            &[("Authorization", "Basic YWRtaW46YWRtaW4=")],
        );
        if unauthenticated <= 5 {
            assert_eq!(r.status, 401, "{method} {path} with Basic auth");
        }
    }
    // Routes that need no token.
    for path in ["/healthz", "/readyz", "/metrics", "/api/v1/openapi.json"] {
        let r = raw(loopback(201), server.http, "GET", path, &[]);
        assert_eq!(r.status, 200, "{path}: {}", r.text);
    }
}

#[test]
fn a_reviewer_stops_the_robot_without_a_lease() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let reviewer = server.token("reviewer", "rev-1");
    let nurse = server.token("nurse", "nurse-1");
    assert_eq!(c.phase(&reviewer), "idle");

    let r = c.post(
        "/api/v1/robot/emergency-stop",
        &reviewer,
        &json!({"reason": "a drill"}),
    );
    assert_eq!(r.status, 200, "{}", r.text);
    assert_eq!(r.json()["phase"], "emergency_stopped");
    assert!(r.json()["warning"].is_null());
    // The state may lag the command's answer by a tick.
    let state = wait_for(
        Duration::from_secs(2),
        "emergency_stopped in the state",
        || {
            let s = c.get("/api/v1/robot/state", &reviewer).json();
            (s["phase"] == "emergency_stopped").then_some(s)
        },
    );
    assert!(state["lease"].is_null());

    // No body, or one that cannot be read, stops all the same.
    let r = c.request(
        "POST",
        "/api/v1/robot/emergency-stop",
        Some(&reviewer),
        None,
    );
    assert_eq!(r.status, 200, "{}", r.text);
    let r = c.request(
        "POST",
        "/api/v1/robot/emergency-stop",
        Some(&reviewer),
        Some("{\"reason\": "),
    );
    assert_eq!(r.status, 200, "{}", r.text);
    assert!(r.json()["warning"].is_string());

    // Releasing it needs the lease; the robot stays stopped without one.
    let r = c.post(
        "/api/v1/robot/release-emergency-stop",
        &nurse,
        &json!({"lease_id": "x"}),
    );
    assert_eq!(r.status, 409, "{}", r.text);
    assert_eq!(c.phase(&nurse), "emergency_stopped");
    let lease = c.post("/api/v1/robot/lease", &nurse, &json!({})).json()["lease_id"]
        .as_str()
        .unwrap()
        .to_string();
    let r = c.post(
        "/api/v1/robot/release-emergency-stop",
        &nurse,
        &json!({ "lease_id": lease }),
    );
    assert_eq!(r.status, 200, "{}", r.text);
    assert_ne!(r.json()["phase"], "emergency_stopped");
    // The lease comes back by header.
    let r = c.request_with(
        "DELETE",
        "/api/v1/robot/lease",
        Some(&nurse),
        None,
        &[("X-Lease-Id", &lease)],
    );
    assert_eq!(r.status, 200, "{}", r.text);
    assert!(c.get("/api/v1/robot/state", &nurse).json()["lease"].is_null());
}

#[test]
fn health_metrics_and_the_openapi_document() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let admin = server.admin_token.clone();

    let r = c.request("GET", "/healthz", None, None);
    assert_eq!((r.status, r.text.as_str()), (200, "ok"));
    let r = c.request("GET", "/readyz", None, None);
    assert_eq!(r.status, 200, "{}", r.text);

    assert_eq!(c.get("/api/v1/robot/state", &admin).status, 200);
    assert_eq!(c.get("/api/v1/patients/12345", &admin).status, 404);
    let r = c.get("/api/v1/no/such/route", &admin);
    assert_eq!(r.status, 404);
    assert_eq!(r.json()["error"]["code"], "not_found");
    let r = c.request("PATCH", "/api/v1/patients", Some(&admin), Some("{}"));
    assert_eq!(r.status, 405);
    assert_eq!(r.json()["error"]["code"], "method_not_allowed");

    let m = c.request("GET", "/metrics", None, None);
    assert_eq!(m.status, 200);
    assert!(m.header("content-type").unwrap().starts_with("text/plain"));
    assert!(
        m.text.contains("nursebot_tick_lateness_seconds_bucket"),
        "{}",
        m.text
    );
    assert!(
        m.text.contains(
            r#"nursebot_requests_total{protocol="http",route="/api/v1/robot/state",status="200"} 1"#
        ),
        "{}",
        m.text
    );
    // Routes by template, never by raw path; no secrets.
    assert!(
        m.text
            .contains(r#"route="/api/v1/patients/{id}",status="404""#),
        "{}",
        m.text
    );
    assert!(!m.text.contains("12345"));
    assert!(!m.text.contains(&admin) && !m.text.contains("nbt_"));

    let doc = c.request("GET", "/api/v1/openapi.json", None, None);
    assert_eq!(doc.status, 200);
    let doc = doc.json();
    assert!(
        doc["openapi"].as_str().unwrap().starts_with("3.1"),
        "{}",
        doc["openapi"]
    );
    let patients = &doc["paths"]["/api/v1/patients"];
    assert!(patients["post"].is_object() && patients["get"].is_object());
    assert!(doc["paths"]["/api/v1/robot/events"]["get"].is_object());
    assert_eq!(
        doc["components"]["securitySchemes"]["bearer"]["scheme"],
        "bearer"
    );
    // Every route of the role matrix is documented.
    for (method, path, _) in rest_role_matrix() {
        assert!(
            doc["paths"][path][method.to_ascii_lowercase()].is_object(),
            "{method} {path} is not documented"
        );
    }
}

#[test]
fn the_event_stream_sends_state_and_telemetry_and_ends_with_the_server() {
    let mut server = TestServer::start();
    let reviewer = server.token("reviewer", "rev-1");
    let mut events = EventStream::open(&server, &reviewer);
    // A generous bound on a busy machine: the stream's first events, not its pace, are tested.
    events.read_until(Duration::from_secs(20), |e| {
        e.seen.contains("event: state\n") && e.seen.contains("event: telemetry\n")
    });
    let seen = &events.seen;
    assert!(seen.starts_with("HTTP/1.1 200"), "{seen}");
    assert!(
        seen.to_ascii_lowercase()
            .contains("content-type: text/event-stream"),
        "{seen}"
    );
    assert!(seen.contains("event: state\n"), "no state event: {seen}");
    assert!(
        seen.contains("event: telemetry\n"),
        "no telemetry event: {seen}"
    );
    let state = events
        .first("state")
        .unwrap_or_else(|| panic!("a state event's data: {seen}"));
    assert_eq!(state["phase"], "idle");
    assert!(state["robot_time_s"].as_f64().unwrap() > 0.0);

    // Without a token: 401, not a stream.
    let r = raw(loopback(3), server.http, "GET", "/api/v1/robot/events", &[]);
    assert_eq!(r.status, 401);

    // A stream still open does not keep the server from stopping.
    let (tx, rx) = std::sync::mpsc::channel();
    let stopper = std::thread::spawn(move || {
        let clean = server.terminate();
        let _ = tx.send(clean);
        server
    });
    let clean = rx
        .recv_timeout(Duration::from_secs(15))
        .expect("the server stops within 15 s with an event stream open");
    assert!(clean, "the server exited cleanly");
    drop(stopper.join());
    drop(events);
}

#[test]
fn guessing_tokens_is_rate_limited() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let statuses: Vec<u16> = (0..15)
        .map(|i| {
            c.get("/api/v1/robot/state", &format!("nbt_{i:064x}"))
                .status
        })
        .collect();
    assert_eq!(statuses[0], 401, "{statuses:?}");
    assert!(statuses[12..].iter().all(|s| *s == 429), "{statuses:?}");
    let r = c.get("/api/v1/robot/state", "nbt_wrong");
    assert_eq!(r.status, 429);
    assert_eq!(r.json()["error"]["code"], "rate_limited");
    assert!(r.header("retry-after").is_some());
    // The limit is this client's: another one gets in.
    let r = raw(
        loopback(9),
        server.http,
        "GET",
        "/api/v1/robot/state",
        &[("Authorization", &format!("Bearer {}", server.admin_token))],
    );
    assert_eq!(r.status, 200, "{}", r.text);
    // No token was logged.
    let log = server.stderr();
    assert!(!log.contains("nbt_"), "a token in the log");
}

/// What an error body must never contain: query text, file paths, panic or debug output.
const INTERNALS: [&str; 12] = [
    "sqlx",
    "sqlite",
    "SELECT ",
    "INSERT ",
    "UPDATE ",
    "/tmp/",
    "/work/",
    "src/",
    ".rs:",
    "panicked",
    "RUST_BACKTRACE",
    "Error {",
];

#[test]
fn logs_and_error_bodies_disclose_no_token_patient_data_or_internals() {
    // The most the server ever logs.
    let server = TestServer::start_logging("trace");
    let c = Client::new(&server);
    let nurse = server.token("nurse", "Nurse L");
    let reviewer = server.token("reviewer", "Reviewer L");
    let ward = "W7-PRIVATE-93";
    let comment = "private-comment-5521";
    let r = c.post(
        "/api/v1/patients",
        &nurse,
        &json!({"ward_code": ward, "height_mm": 1712, "weight_kg": 66}),
    );
    assert_eq!(r.status, 201, "{}", r.text);
    let (transfer, _) = run_aborted_transfer(&server, &c, &nurse);
    wait_for(Duration::from_secs(5), "the aborted outcome", || {
        let d = c
            .get(&format!("/api/v1/transfers/{transfer}"), &nurse)
            .json();
        (d["outcome"] == "aborted").then_some(())
    });
    let r = c.post(
        &format!("/api/v1/transfers/{transfer}/survey"),
        &nurse,
        &json!({"starting": "good", "lifting": "acceptable", "steady": "comfortable",
                "lowering": "good", "overall": "good", "comment": comment}),
    );
    assert_eq!(r.status, 201, "{}", r.text);

    // A run of bad requests: every answer is a typed error with no internals in it.
    let bad: Vec<(&str, String, Option<&str>, Option<String>)> = vec![
        (
            "POST",
            "/api/v1/patients".into(),
            Some(&nurse),
            Some("{\"ward_code\":".into()),
        ),
        (
            "POST",
            "/api/v1/patients".into(),
            Some(&nurse),
            Some(json!({"ward_code": ward, "height_mm": 9999, "weight_kg": 66}).to_string()),
        ),
        (
            "POST",
            "/api/v1/patients".into(),
            Some(&nurse),
            Some(json!({"ward_code": ward, "height_mm": "tall", "weight_kg": 66}).to_string()),
        ),
        (
            "PUT",
            "/api/v1/patients/999999".into(),
            Some(&nurse),
            Some(json!({"ward_code": ward, "height_mm": 1700, "weight_kg": 66}).to_string()),
        ),
        (
            "GET",
            "/api/v1/patients/not-a-number".into(),
            Some(&nurse),
            None,
        ),
        (
            "GET",
            "/api/v1/transfers?since=yesterday".into(),
            Some(&nurse),
            None,
        ),
        (
            "GET",
            "/api/v1/transfers?patient_id=1%27%20OR%201=1".into(),
            Some(&nurse),
            None,
        ),
        (
            "GET",
            "/api/v1/transfers/999999".into(),
            Some(&reviewer),
            None,
        ),
        (
            "POST",
            format!("/api/v1/transfers/{transfer}/survey"),
            Some(&nurse),
            Some(
                json!({"starting": "good", "lifting": "good", "steady": "good",
                        "lowering": "good", "overall": "good"})
                .to_string(),
            ),
        ),
        (
            "POST",
            "/api/v1/robot/lease".into(),
            Some(&reviewer),
            Some(json!({"holder": "r"}).to_string()),
        ),
        (
            "POST",
            "/api/v1/robot/pause".into(),
            Some(&nurse),
            Some(json!({"lease_id": "x"}).to_string()),
        ),
        (
            "GET",
            "/api/v1/robot/state".into(),
            Some("nbt_not_a_token"),
            None,
        ),
        ("GET", "/api/v1/nowhere".into(), Some(&nurse), None),
        ("DELETE", "/api/v1/patients".into(), Some(&nurse), None),
    ];
    for (method, path, token, body) in &bad {
        let r = c.request(method, path, *token, body.as_deref());
        assert!(r.status >= 400, "{method} {path}: {}", r.status);
        for leak in INTERNALS.iter().chain([&ward, &comment]) {
            assert!(
                !r.text.contains(leak),
                "{method} {path} answered {} with `{leak}` in it: {}",
                r.status,
                r.text
            );
        }
        if r.status != 404 && r.status != 405 {
            assert!(
                r.json()["error"]["code"].is_string(),
                "{method} {path}: {}",
                r.text
            );
        }
    }

    // The log names none of it.
    let log = server.stderr();
    assert!(!log.is_empty(), "the server logs");
    for (what, secret) in [
        ("the admin token", server.admin_token.as_str()),
        ("the nurse's token", nurse.as_str()),
        ("the reviewer's token", reviewer.as_str()),
        ("the ward code", ward),
        ("the survey comment", comment),
    ] {
        assert!(!log.contains(secret), "{what} is in the log");
    }

    // The audit log has every command of the transfer with who gave it.
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let db = nursebot_server::db::Db::open(&server.db).await.unwrap();
        let users = db.list_users().await.unwrap();
        let nurse_id = users.iter().find(|u| u.name == "Nurse L").unwrap().id;
        let events = db.events(transfer).await.unwrap();
        for command in ["start", "pause", "resume", "abort"] {
            assert!(
                events.iter().any(|e| e.kind == "command"
                    && e.name == command
                    && e.user_id == Some(nurse_id)),
                "`{command}` is not audited with its nurse: {events:?}"
            );
        }
        db.close().await;
    });
}

#[test]
fn a_revoked_token_stops_working_within_the_cache_interval() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let nurse = server.token("nurse", "nurse-to-revoke");
    assert_eq!(c.get("/api/v1/robot/state", &nurse).status, 200);
    let db = server.db.to_str().expect("a UTF-8 path");
    let list = nursebot_tests::run(&["token", "list", "--db", db], "");
    let listing = String::from_utf8_lossy(&list.stdout);
    let id = listing
        .lines()
        .find(|l| l.contains("nurse-to-revoke"))
        .and_then(|l| l.split('\t').next())
        .expect("the nurse in `token list`")
        .to_string();
    let revoked = nursebot_tests::run(&["token", "revoke", &id, "--db", db], "");
    assert!(revoked.status.success(), "{revoked:?}");
    // The server checked the token before the revocation and may let it through from its cache
    // for `CACHE_TTL`; once that has passed the very next request must be refused. The wait is
    // the behaviour under test (the cache's lifetime must elapse), and a slow machine only
    // makes it longer, so the check cannot fail for want of time.
    std::thread::sleep(nursebot_server::auth::CACHE_TTL);
    let r = c.get("/api/v1/robot/state", &nurse);
    assert_eq!(
        r.status, 401,
        "still let in after the cache interval: {}",
        r.text
    );
    assert_eq!(
        c.get("/api/v1/robot/state", &server.admin_token).status,
        200
    );
}

// --- found by schemathesis (scripts/schemathesis.sh) ---------------------------------------------

#[test]
fn an_empty_integer_query_parameter_is_refused_and_an_empty_text_one_is_absent() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let admin = server.admin_token.clone();
    // `patient_id` is an integer in the OpenAPI document; an empty one is none.
    for query in ["patient_id=", "limit=", "offset="] {
        let r = c.get(&format!("/api/v1/transfers?{query}"), &admin);
        assert_eq!(r.status, 400, "{query}: {}", r.text);
        assert_eq!(r.json()["error"]["code"], "invalid_argument", "{query}");
        assert_eq!(r.field(), query.trim_end_matches('='), "{query}");
    }
    let r = c.get("/api/v1/transfers?since=&outcome=", &admin);
    assert_eq!(r.status, 200, "{}", r.text);
}

#[test]
fn the_openapi_document_describes_the_optional_lease_body_and_one_server_sent_event() {
    let server = TestServer::start();
    let c = Client::new(&server);
    let doc = c.request("GET", "/api/v1/openapi.json", None, None).json();
    // Taking the lease needs no body, and the server takes none.
    let lease = &doc["paths"]["/api/v1/robot/lease"]["post"]["requestBody"];
    assert_ne!(lease["required"], true, "{lease}");
    let r = c.request(
        "POST",
        "/api/v1/robot/lease",
        Some(&server.admin_token),
        None,
    );
    assert_eq!(r.status, 200, "{}", r.text);
    // The event stream is described event by event, as SSE clients read it.
    let events = &doc["paths"]["/api/v1/robot/events"]["get"]["responses"]["200"]["content"]["text/event-stream"]
        ["schema"];
    assert_eq!(
        events["$ref"], "#/components/schemas/ServerEvent",
        "{events}"
    );
    let event = &doc["components"]["schemas"]["ServerEvent"];
    for field in ["event", "data"] {
        assert_eq!(event["properties"][field]["type"], "string", "{event}");
    }
}
