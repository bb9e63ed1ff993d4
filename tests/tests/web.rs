//! What the web app stands on, end to end against the real `nursebot serve`: the page and its
//! embedded assets (no token, content types, ETags and 304s, a strict Content-Security-Policy,
//! 404 for anything else), `GET /api/v1/me` and `GET /api/v1/robot/limits`, the back-pressure
//! maps on the event stream, and the server-rendered SVG figures of a whole transfer run on the
//! accelerated simulated robot (content type, roles, filters, bad input).

use nursebot_server::auth::Role;
use nursebot_server::proto::SetSpeedRequest;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_server::rest::rest_role_matrix;
use nursebot_tests::TestServer;
use serde_json::{Value, json};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// One answer.
struct Reply {
    status: u16,
    headers: Vec<(String, String)>,
    text: String,
}

impl Reply {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }

    fn json(&self) -> Value {
        serde_json::from_str(&self.text)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {} {}", self.status, self.text))
    }
}

fn request(
    server: &TestServer,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<Value>,
    extra: &[(&str, &str)],
) -> Reply {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(20)))
        .build()
        .into();
    let mut b = ureq::http::Request::builder()
        .method(method)
        .uri(server.url(path));
    if let Some(t) = token {
        b = b.header("Authorization", format!("Bearer {t}"));
    }
    for (k, v) in extra {
        b = b.header(*k, *v);
    }
    let response = match body {
        Some(v) => agent.run(
            b.header("Content-Type", "application/json")
                .body(v.to_string())
                .unwrap(),
        ),
        None => agent.run(b.body(()).unwrap()),
    };
    let mut response = response.unwrap_or_else(|e| panic!("{method} {path}: {e}"));
    Reply {
        status: response.status().as_u16(),
        headers: response
            .headers()
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_str().unwrap_or("").to_string()))
            .collect(),
        text: response.body_mut().read_to_string().unwrap_or_default(),
    }
}

fn get(server: &TestServer, path: &str, token: Option<&str>) -> Reply {
    request(server, "GET", path, token, None, &[])
}

fn post(server: &TestServer, path: &str, token: &str, body: Value) -> Reply {
    request(server, "POST", path, Some(token), Some(body), &[])
}

fn wait_for<T>(what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < until, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn the_page_and_its_assets_are_served_without_a_token() {
    let server = TestServer::start();
    let page = get(&server, "/", None);
    assert_eq!(page.status, 200, "{}", page.text);
    assert_eq!(
        page.header("content-type"),
        Some("text/html; charset=utf-8")
    );
    assert_eq!(page.header("cache-control"), Some("no-cache"));
    let csp = page.header("content-security-policy").unwrap_or_default();
    assert!(
        csp.contains("script-src 'self'") && csp.contains("frame-ancestors 'none'"),
        "{csp}"
    );
    assert!(
        page.text
            .contains("<script type=\"module\" src=\"/assets/app.js\">")
    );

    // Every module the page loads, and every module those import, is served with its type.
    let mut pending = vec![
        "app.js".to_string(),
        "app.css".to_string(),
        "icon.svg".to_string(),
    ];
    let mut seen = Vec::new();
    while let Some(name) = pending.pop() {
        if seen.contains(&name) {
            continue;
        }
        let r = get(&server, &format!("/assets/{name}"), None);
        assert_eq!(r.status, 200, "{name}: {}", r.text);
        let want = match name.rsplit('.').next() {
            Some("js") => "text/javascript; charset=utf-8",
            Some("css") => "text/css; charset=utf-8",
            _ => "image/svg+xml",
        };
        assert_eq!(r.header("content-type"), Some(want), "{name}");
        assert_eq!(r.header("x-content-type-options"), Some("nosniff"));
        for import in r.text.split("} from './").skip(1) {
            pending.push(import.split('\'').next().unwrap().to_string());
        }
        seen.push(name);
    }
    assert!(seen.len() >= 8, "{seen:?}");

    // The browser's copy is revalidated with the ETag: 304, no body.
    let css = get(&server, "/assets/app.css", None);
    let etag = css.header("etag").expect("an ETag").to_string();
    assert!(etag.starts_with('"') && etag.len() > 10, "{etag}");
    let again = request(
        &server,
        "GET",
        "/assets/app.css",
        None,
        None,
        &[("If-None-Match", &etag)],
    );
    assert_eq!(again.status, 304);
    assert!(again.text.is_empty());
    assert_eq!(again.header("etag"), Some(etag.as_str()));
    let changed = request(
        &server,
        "GET",
        "/assets/app.css",
        None,
        None,
        &[("If-None-Match", "\"old\"")],
    );
    assert_eq!(changed.status, 200);

    // Anything else is a 404, and the API still wants its token.
    for path in [
        "/assets/nope.js",
        "/assets/../Cargo.toml",
        "/assets/index.html",
        "/index.php",
    ] {
        let r = get(&server, path, None);
        assert_eq!(r.status, 404, "{path}: {}", r.text);
        assert_eq!(r.json()["error"]["code"], "not_found");
    }
    assert_eq!(get(&server, "/api/v1/me", None).status, 401);
}

#[test]
fn me_and_the_limits_tell_the_page_what_it_may_do_and_show() {
    let server = TestServer::start();
    let matrix = rest_role_matrix();
    for role in Role::ALL {
        let token = server.token(role.name(), &format!("{} tablet", role.name()));
        let me = get(&server, "/api/v1/me", Some(&token));
        assert_eq!(me.status, 200, "{}", me.text);
        let me = me.json();
        assert_eq!(me["role"], role.name());
        assert_eq!(me["name"], format!("{} tablet", role.name()));
        let allowed: Vec<String> = me["allowed"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect();
        let expected: Vec<String> = matrix
            .iter()
            .filter(|(_, _, roles)| roles.contains(&role))
            .map(|(m, p, _)| format!("{m} {p}"))
            .collect();
        assert_eq!(allowed, expected, "{role:?}");
    }
    let reviewer = server.token("reviewer", "rev");
    let me = get(&server, "/api/v1/me", Some(&reviewer)).json();
    let allowed = me["allowed"].to_string();
    assert!(!allowed.contains("POST /api/v1/robot/lease"), "{allowed}");
    assert!(
        allowed.contains("POST /api/v1/robot/emergency-stop"),
        "{allowed}"
    );

    let limits = get(&server, "/api/v1/robot/limits", Some(&reviewer));
    assert_eq!(limits.status, 200, "{}", limits.text);
    let l = limits.json();
    assert_eq!(l["patient"]["height_min_mm"], 1500.0);
    assert_eq!(l["patient"]["height_max_mm"], 1880.0);
    assert_eq!(l["patient"]["weight_min_kg"], 50.0);
    assert_eq!(l["patient"]["weight_max_kg"], 90.0);
    assert_eq!(l["body_angle_min_deg"], 10.0);
    assert_eq!(l["body_angle_max_deg"], 25.0);
    assert_eq!(l["rod_force_max_n"], 2500.0);
    assert_eq!(l["heartbeat_timeout_ms"], 500.0);
    assert_eq!(l["pressure_rows"], 16);
    assert_eq!(l["pressure_cols"], 10);
    let bed = l["surfaces"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["kind"] == "bed")
        .cloned()
        .expect("beds");
    assert_eq!(
        bed,
        json!({"kind": "bed", "default_mm": 550.0, "min_mm": 400.0, "max_mm": 750.0})
    );
    // The limits shown are the limits enforced.
    let nurse = server.token("nurse", "nurse");
    let r = post(
        &server,
        "/api/v1/patients",
        &nurse,
        json!({"ward_code": "W1", "height_mm": 1881, "weight_kg": 60}),
    );
    assert_eq!(r.status, 400);
    assert_eq!(r.json()["error"]["field"], "height_mm");
}

#[test]
fn the_event_stream_carries_back_pressure_maps() {
    let server = TestServer::start();
    let reviewer = server.token("reviewer", "rev");
    let mut s = TcpStream::connect(server.http).unwrap();
    s.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    write!(
        s,
        "GET /api/v1/robot/events HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {reviewer}\r\n\r\n"
    )
    .unwrap();
    let started = Instant::now();
    let mut seen = String::new();
    let mut buf = [0u8; 8192];
    let map = loop {
        if let Some(data) = seen
            .split("event: pressure\n")
            .nth(1)
            .and_then(|rest| rest.lines().next())
            .and_then(|l| l.strip_prefix("data: "))
            .and_then(|d| serde_json::from_str::<Value>(d).ok())
        {
            break data;
        }
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "no pressure event within 5 s: {seen}"
        );
        if let Ok(n) = s.read(&mut buf) {
            seen.push_str(&String::from_utf8_lossy(&buf[..n]));
        }
    };
    assert_eq!(map["rows"], 16);
    assert_eq!(map["cols"], 10);
    assert_eq!(map["kpa"].as_array().unwrap().len(), 160);
    assert!(map["robot_time_s"].as_f64().unwrap() > 0.0);
}

/// Sets the simulated robot's speed over gRPC.
fn set_speed(server: &TestServer, engineer: &str, as_fast_as_possible: bool, factor: f64) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut sim = SimulationClient::connect(server.grpc_url()).await.unwrap();
        let mut req = tonic::Request::new(SetSpeedRequest {
            factor,
            as_fast_as_possible,
        });
        req.metadata_mut().insert(
            "authorization",
            format!("Bearer {engineer}").parse().unwrap(),
        );
        sim.set_speed(req).await.expect("SetSpeed");
    });
}

/// A whole chair-to-bed transfer as fast as the simulated robot goes, over REST; its id.
fn completed_transfer(server: &TestServer, nurse: &str, engineer: &str) -> i64 {
    let patient = post(
        server,
        "/api/v1/patients",
        nurse,
        json!({"ward_code": "W3-7", "height_mm": 1700, "weight_kg": 70}),
    )
    .json()["id"]
        .as_i64()
        .unwrap();
    let lease = post(server, "/api/v1/robot/lease", nurse, json!({})).json()["lease_id"]
        .as_str()
        .unwrap()
        .to_string();
    set_speed(server, engineer, true, 0.0);
    let stop = Arc::new(AtomicBool::new(false));
    let beat = {
        let (stop, url, token, lease) = (
            stop.clone(),
            server.url("/api/v1/robot/heartbeat"),
            nurse.to_string(),
            lease.clone(),
        );
        std::thread::spawn(move || {
            let agent: ureq::Agent = ureq::Agent::config_builder()
                .http_status_as_error(false)
                .build()
                .into();
            while !stop.load(Ordering::Relaxed) {
                let _ = agent
                    .post(&url)
                    .header("Authorization", format!("Bearer {token}"))
                    .send_json(json!({ "lease_id": lease }));
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    let r = post(
        server,
        "/api/v1/robot/transfers",
        nurse,
        json!({"lease_id": lease, "patient_id": patient, "from": {"kind": "chair"}, "to": {"kind": "bed"}}),
    );
    assert_eq!(r.status, 201, "{}", r.text);
    let id = r.json()["transfer_id"].as_i64().unwrap();
    let phase = |want: &str| {
        wait_for(want, || {
            (get(server, "/api/v1/robot/state", Some(nurse)).json()["phase"] == want).then_some(())
        })
    };
    phase("awaiting_sling");
    let r = post(
        server,
        "/api/v1/robot/confirm-sling",
        nurse,
        json!({ "lease_id": lease }),
    );
    assert_eq!(r.status, 200, "{}", r.text);
    phase("completed");
    stop.store(true, Ordering::Relaxed);
    beat.join().unwrap();
    wait_for("the completed record", || {
        (get(server, &format!("/api/v1/transfers/{id}"), Some(nurse)).json()["outcome"]
            == "completed")
            .then_some(())
    });
    id
}

#[test]
fn a_transfers_figures_are_svg_with_the_roles_of_their_records() {
    let server = TestServer::start();
    let nurse = server.token("nurse", "nurse");
    let engineer = server.token("engineer", "eng");
    let reviewer = server.token("reviewer", "rev");
    let id = completed_transfer(&server, &nurse, &engineer);
    let r = post(
        &server,
        &format!("/api/v1/transfers/{id}/survey"),
        &nurse,
        json!({"starting": "good", "lifting": "uncomfortable", "steady": "comfortable", "lowering": "good", "overall": "acceptable", "comment": "cold but fine"}),
    );
    assert_eq!(r.status, 201, "{}", r.text);

    let forces = get(
        &server,
        &format!("/api/v1/transfers/{id}/forces.svg"),
        Some(&reviewer),
    );
    assert_eq!(forces.status, 200, "{}", forces.text);
    assert_eq!(forces.header("content-type"), Some("image/svg+xml"));
    assert!(
        forces
            .text
            .starts_with("<svg xmlns=\"http://www.w3.org/2000/svg\"")
    );
    for rod in 1..=4 {
        assert!(
            forces.text.contains(&format!("data-rod=\"{rod}\" d=\"M")),
            "rod {rod}"
        );
    }
    assert!(forces.text.contains("Rod rating 2500 N"));
    assert!(forces.text.contains("Rod force (N)"));
    for stage in ["approach", "lift", "steady transport", "lower"] {
        assert!(forces.text.contains(&format!(">{stage}</text>")), "{stage}");
    }
    // Engineers read telemetry, so they may have the force plot but not the records' figures.
    assert_eq!(
        get(
            &server,
            &format!("/api/v1/transfers/{id}/forces.svg"),
            Some(&engineer)
        )
        .status,
        200
    );
    assert_eq!(
        get(
            &server,
            &format!("/api/v1/transfers/{id}/pressure.svg"),
            Some(&engineer)
        )
        .status,
        403
    );

    let pressure = get(
        &server,
        &format!("/api/v1/transfers/{id}/pressure.svg"),
        Some(&reviewer),
    );
    assert_eq!(pressure.status, 200, "{}", pressure.text);
    assert_eq!(pressure.header("content-type"), Some("image/svg+xml"));
    for stage in ["starting", "lifting", "steady", "lowering"] {
        assert!(
            pressure.text.contains(&format!("<title>{stage}: peak ")),
            "{stage}"
        );
        assert!(
            pressure
                .text
                .contains(&format!("<title>{stage}: mean rate ")),
            "{stage}"
        );
    }
    assert!(pressure.text.contains("Back pressure (kPa)"));

    let comfort = get(&server, "/api/v1/reports/comfort.svg", Some(&reviewer));
    assert_eq!(comfort.status, 200, "{}", comfort.text);
    assert_eq!(comfort.header("content-type"), Some("image/svg+xml"));
    assert!(comfort.text.contains("1 survey"), "{}", comfort.text);
    assert!(
        comfort
            .text
            .contains("<title>lifting: 1 uncomfortable</title>")
    );
    assert!(
        comfort
            .text
            .contains("<title>overall: 1 acceptable</title>")
    );
    // The same filter as the JSON report: none match, and a bad one names its field.
    let none = get(
        &server,
        "/api/v1/reports/comfort.svg?outcome=aborted",
        Some(&reviewer),
    );
    assert!(none.text.contains("No surveys match"), "{}", none.text);
    let bad = get(
        &server,
        "/api/v1/reports/comfort.svg?outcome=exploded",
        Some(&reviewer),
    );
    assert_eq!(bad.status, 400);
    assert_eq!(bad.json()["error"]["field"], "outcome");
    let bad = get(
        &server,
        "/api/v1/reports/comfort.svg?colour=red",
        Some(&reviewer),
    );
    assert_eq!(
        (bad.status, bad.json()["error"]["field"].clone()),
        (400, json!("colour"))
    );
    assert_eq!(
        get(&server, "/api/v1/reports/comfort.svg", Some(&engineer)).status,
        403
    );
    assert_eq!(
        get(&server, "/api/v1/reports/comfort.svg", None).status,
        401
    );

    // Unknown transfers are 404s, bad ids 400s naming the field.
    let r = get(
        &server,
        "/api/v1/transfers/9999/forces.svg",
        Some(&reviewer),
    );
    assert_eq!(r.status, 404, "{}", r.text);
    let r = get(
        &server,
        "/api/v1/transfers/9999/pressure.svg",
        Some(&reviewer),
    );
    assert_eq!(r.status, 404, "{}", r.text);
    let r = get(&server, "/api/v1/transfers/x/forces.svg", Some(&reviewer));
    assert_eq!(
        (r.status, r.json()["error"]["field"].clone()),
        (400, json!("id"))
    );

    // The figures are documented.
    let doc = get(&server, "/api/v1/openapi.json", None).json();
    for path in [
        "/api/v1/transfers/{id}/forces.svg",
        "/api/v1/transfers/{id}/pressure.svg",
        "/api/v1/reports/comfort.svg",
    ] {
        assert!(
            doc["paths"][path]["get"]["responses"]["200"]["content"]["image/svg+xml"].is_object(),
            "{path}"
        );
    }
}
