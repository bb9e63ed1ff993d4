//! What the web app stands on, end to end against the real `nursebot serve`: the page and its
//! embedded assets (no token, content types, ETags and 304s, a strict Content-Security-Policy,
//! 404 for anything else), `GET /api/v1/me` and `GET /api/v1/robot/limits`, the back-pressure
//! maps on the event stream, and the server-rendered SVG figures of a whole transfer run on the
//! accelerated simulated robot (content type, roles, filters, bad input).

use nursebot_server::auth::Role;
use nursebot_server::rest::rest_role_matrix;
use nursebot_tests::rest::{Client, EventStream, Heartbeat, Reply, web_app_assets};
use nursebot_tests::rpc::set_speed_blocking;
use nursebot_tests::{TestServer, wait_for};
use serde_json::{Value, json};
use std::time::Duration;

/// How long a test waits for the accelerated robot or its records.
const SOON: Duration = Duration::from_secs(60);

fn request(
    server: &TestServer,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<Value>,
    extra: &[(&str, &str)],
) -> Reply {
    let body = body.map(|b| b.to_string());
    Client::new(server).request_with(method, path, token, body.as_deref(), extra)
}

fn get(server: &TestServer, path: &str, token: Option<&str>) -> Reply {
    request(server, "GET", path, token, None, &[])
}

fn post(server: &TestServer, path: &str, token: &str, body: Value) -> Reply {
    request(server, "POST", path, Some(token), Some(body), &[])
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
    let seen: Vec<String> = web_app_assets(|name| get(&server, &format!("/assets/{name}"), None))
        .into_iter()
        .map(|(name, _)| name)
        .collect();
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
    let mut events = EventStream::open(&server, &reviewer);
    events.read_until(SOON, |e| e.first("pressure").is_some());
    let map = events
        .first("pressure")
        .unwrap_or_else(|| panic!("no pressure event: {}", events.seen));
    assert_eq!(map["rows"], 16);
    assert_eq!(map["cols"], 10);
    assert_eq!(map["kpa"].as_array().unwrap().len(), 160);
    assert!(map["robot_time_s"].as_f64().unwrap() > 0.0);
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
    set_speed_blocking(server, engineer, 0.0, true);
    let beat = Heartbeat::start(server, nurse, &lease);
    let r = post(
        server,
        "/api/v1/robot/transfers",
        nurse,
        json!({"lease_id": lease, "patient_id": patient, "from": {"kind": "chair"}, "to": {"kind": "bed"}}),
    );
    assert_eq!(r.status, 201, "{}", r.text);
    let id = r.json()["transfer_id"].as_i64().unwrap();
    let phase = |want: &str| {
        wait_for(SOON, want, || {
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
    drop(beat);
    wait_for(SOON, "the completed record", || {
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

    // The recorder stores telemetry in batches, so the last samples of a transfer that has
    // just completed may land a batch later: wait until the plot runs to the last stage.
    let forces = wait_for(
        Duration::from_secs(30),
        "the force plot to reach the lowering",
        || {
            let r = get(
                &server,
                &format!("/api/v1/transfers/{id}/forces.svg"),
                Some(&reviewer),
            );
            (r.status != 200 || r.text.contains(">lower</text>")).then_some(r)
        },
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
