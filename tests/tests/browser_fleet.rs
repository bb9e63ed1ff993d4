//! The web app on the fleet (issue 16): `nursebot fleet serve` over a real PostgreSQL started by
//! the test (tests/src/postgres.rs) serves the robot's page and files, marked as the fleet's, with
//! the same ETags and Content-Security-Policy; its `GET /api/v1/me` lists only the review routes,
//! and the fleet page's overview reads each robot's last contact and status. In a real headless
//! Chromium a reviewer signs in with a fleet token, finds a transfer a robot (`nursebot serve` on
//! the simulated robot) synced in the history with its robot, filters by robot, opens it, reads
//! the comfort report and the robots page, and sees nothing that commands a robot. The screens are
//! saved to `target/screenshots/`; `NURSEBOT_WRITE_DOCS=1 cargo test -p nursebot-tests --test
//! browser_fleet` refreshes docs/screenshots/fleet-*.png.

use nursebot_tests::fleet::{FleetServer, fleet_token, start_syncing_robot, wait_synced};
use nursebot_tests::postgres::PgServer;
use nursebot_tests::rest::{Client, Heartbeat, Reply, web_app_assets};
use nursebot_tests::rpc::set_speed_blocking;
use nursebot_tests::webdriver::{Driver, Session, browser_binaries};
use nursebot_tests::{TempDir, TestServer, repo_root, wait_for};
use robot_core::control::Phase;
use serde_json::{Value, json};
use std::time::Duration;

/// Longest wait for anything the page shows.
const WAIT: Duration = Duration::from_secs(30);
/// Longest wait for the simulated robot or its sync (a busy shared machine).
const SLOW: Duration = Duration::from_secs(180);
/// A staff desktop's screen, CSS px.
const DESKTOP: (u32, u32) = (1280, 800);

/// A request to a whole URL (the fleet's or a robot's), through the tests' shared client.
fn call(
    method: &str,
    url: &str,
    token: Option<&str>,
    extra: &[(&str, &str)],
    body: Option<Value>,
) -> Reply {
    let body = body.map(|b| b.to_string());
    Client::at("").request_with(method, url, token, body.as_deref(), extra)
}

fn get(url: &str, token: Option<&str>) -> Reply {
    call("GET", url, token, &[], None)
}

/// The fleet page's row of a robot, from the overview.
fn overview_of(fleet: &FleetServer, reviewer: &str, robot: &str) -> Value {
    let r = get(&fleet.url("/api/v1/fleet/overview"), Some(reviewer));
    assert_eq!(r.status, 200, "{}", r.text);
    r.json()["robots"]
        .as_array()
        .expect("robots")
        .iter()
        .find(|x| x["robot_id"] == robot)
        .unwrap_or_else(|| panic!("no {robot} in {}", r.text))
        .clone()
}

#[test]
fn the_fleet_serves_the_web_app_with_etags_and_its_csp_and_tells_a_reviewer_what_it_may_call() {
    let pg = PgServer::start();
    let database_url = pg.create_database("fleet");
    let logs = TempDir::new("fleet-web-logs");
    let fleet = FleetServer::start(&database_url, "127.0.0.1:0", logs.path());

    // The page: the robot's, marked as the fleet's, with the app's headers.
    let page = get(&fleet.url("/"), None);
    assert_eq!(page.status, 200, "{}", page.text);
    assert_eq!(
        page.header("content-type"),
        Some("text/html; charset=utf-8")
    );
    assert_eq!(page.header("cache-control"), Some("no-cache"));
    assert_eq!(page.header("x-frame-options"), Some("DENY"));
    let csp = page.header("content-security-policy").unwrap_or_default();
    assert_eq!(csp, nursebot_server::web::CONTENT_SECURITY_POLICY);
    assert!(
        page.text.contains(nursebot_server::web::FLEET_HTML_TAG),
        "{}",
        page.text
    );
    let robot_page = std::fs::read_to_string(repo_root().join("server/web/index.html"))
        .expect("the page's source");
    assert_ne!(page.text, robot_page, "the fleet's page is not marked");
    let etag = page.header("etag").expect("an ETag").to_string();
    let again = call(
        "GET",
        &fleet.url("/"),
        None,
        &[("If-None-Match", &etag)],
        None,
    );
    assert_eq!(again.status, 304);
    assert!(again.text.is_empty());

    // Every module the page loads, and those they import: the robot's bytes, types and ETags.
    let assets = web_app_assets(|name| get(&fleet.url(&format!("/assets/{name}")), None));
    for (name, r) in &assets {
        let source = std::fs::read_to_string(repo_root().join("server/web").join(name))
            .expect("the asset's source");
        assert_eq!(r.text, source, "{name} differs from server/web/{name}");
        let tag = r.header("etag").expect("an ETag");
        let fresh = call(
            "GET",
            &fleet.url(&format!("/assets/{name}")),
            None,
            &[("If-None-Match", tag)],
            None,
        );
        assert_eq!(fresh.status, 304, "{name}");
    }
    let seen: Vec<&str> = assets.iter().map(|(n, _)| n.as_str()).collect();
    assert!(seen.contains(&"fleet.js"), "{seen:?}");
    for path in [
        "/assets/nope.js",
        "/assets/index.html",
        "/assets/../Cargo.toml",
    ] {
        let r = get(&fleet.url(path), None);
        assert_eq!(r.status, 404, "{path}: {}", r.text);
    }

    // Who signed in, and what the page may call: the review routes, nothing that commands a robot.
    let robot = fleet_token(&database_url, "robot", "ward 3 robot", Some("ward3-a"));
    let _quiet = fleet_token(&database_url, "robot", "ward 5 robot", Some("ward5-b"));
    let reviewer = fleet_token(&database_url, "reviewer", "Quality review", None);
    assert_eq!(get(&fleet.url("/api/v1/me"), None).status, 401);
    assert_eq!(
        get(&fleet.url("/api/v1/me"), Some("nbt_not_a_token")).status,
        401
    );
    let refused = get(&fleet.url("/api/v1/me"), Some(&robot));
    assert_eq!(refused.status, 403, "{}", refused.text);
    assert!(refused.text.contains("robot token"), "{}", refused.text);
    let me = get(&fleet.url("/api/v1/me"), Some(&reviewer));
    assert_eq!(me.status, 200, "{}", me.text);
    let me = me.json();
    assert_eq!(me["name"], "Quality review");
    assert_eq!(me["role"], "reviewer");
    let allowed: Vec<&str> = me["allowed"]
        .as_array()
        .expect("allowed")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    for want in [
        "GET /api/v1/transfers",
        "GET /api/v1/transfers/{id}",
        "GET /api/v1/surveys.csv",
        "GET /api/v1/reports/comfort",
        "GET /api/v1/fleet/overview",
    ] {
        assert!(allowed.contains(&want), "{want} missing from {allowed:?}");
    }
    // Every route the page is told of is served to the reviewer.
    for route in &allowed {
        let path = route.strip_prefix("GET ").expect("a GET route");
        let path = if path.contains("{id}") {
            path.replace("{id}", "1") + "?robot=ward3-a"
        } else {
            path.to_string()
        };
        let r = get(&fleet.url(&path), Some(&reviewer));
        if route.contains("{id}") {
            // No transfer yet: a 404 that names it, not an unknown route.
            assert_eq!(r.status, 404, "{path}: {}", r.text);
            assert!(r.text.contains("has no transfer 1"), "{path}: {}", r.text);
        } else {
            assert_eq!(r.status, 200, "{path}: {}", r.text);
        }
    }
    assert!(
        !allowed
            .iter()
            .any(|r| r.contains("/robot/") || r.starts_with("POST")),
        "{allowed:?}"
    );

    // The overview: a robot that never pushed, then one that did with its status.
    let quiet = overview_of(&fleet, &reviewer, "ward3-a");
    assert!(quiet["last_contact_at"].is_null(), "{quiet}");
    assert!(quiet["phase"].is_null(), "{quiet}");
    assert_eq!(quiet["transfers"], 0);
    let batch = json!({
        "robot_id": "ward3-a",
        "after": {"records": 0, "telemetry": [0, -1], "maps": [0, -1]},
        "records": [{"seq": 1, "table": "patients", "row": {
            "local_id": 1, "ward_code": "W3-7", "height_mm": 1700.0, "weight_kg": 70.0,
            "created_at": "2026-12-01T08:00:00.000Z", "updated_at": "2026-12-01T08:00:00.000Z"
        }}],
        "status": {
            "robot": {"phase_code": Phase::Lift.code(), "transfer": 4},
            "backlog": {"records": 1, "telemetry": 250, "maps": 5},
        },
    });
    let pushed = call(
        "POST",
        &fleet.url("/api/v1/fleet/push"),
        Some(&robot),
        &[],
        Some(batch),
    );
    assert_eq!(pushed.status, 200, "{}", pushed.text);
    let seen = overview_of(&fleet, &reviewer, "ward3-a");
    assert_eq!(seen["phase"], "lift", "{seen}");
    assert_eq!(seen["current_transfer"], 4, "{seen}");
    assert_eq!(
        seen["backlog_at_last_push"],
        json!({"records": 1, "telemetry": 250, "maps": 5})
    );
    assert!(seen["last_contact_at"].is_string(), "{seen}");
    let age = seen["since_contact_s"].as_f64().expect("the contact's age");
    assert!((0.0..60.0).contains(&age), "{seen}");
    assert!(overview_of(&fleet, &reviewer, "ward5-b")["last_contact_at"].is_null());
    // A robot token reads no review data.
    assert_eq!(
        get(&fleet.url("/api/v1/fleet/overview"), Some(&robot)).status,
        403
    );
}

/// A robot that syncs to the fleet, with the tokens its scripted nurse uses.
struct Robot {
    id: String,
    server: TestServer,
    nurse: String,
    _dir: TempDir,
}

impl Robot {
    fn start(id: &str, fleet_url: &str, token: &str) -> Self {
        let dir = TempDir::new("fleet-web-robot");
        let (server, _) = start_syncing_robot(&dir, id, fleet_url, token, None);
        let nurse = server.token("nurse", "Ward 3 tablet");
        let engineer = server.token("engineer", "sim-speed");
        set_speed_blocking(&server, &engineer, 0.0, true);
        Self {
            id: id.to_string(),
            server,
            nurse,
            _dir: dir,
        }
    }

    /// One whole chair-to-bed transfer over REST, as fast as the simulated robot goes, and its
    /// survey; the transfer's id.
    fn transfer_with_survey(&self, comment: &str) -> i64 {
        let c = Client::new(&self.server);
        let patient = c.create_patient(&self.nurse);
        let lease = c.post("/api/v1/robot/lease", &self.nurse, &json!({}));
        assert_eq!(lease.status, 200, "{}", lease.text);
        let lease = lease.json()["lease_id"]
            .as_str()
            .expect("a lease")
            .to_string();
        let _beat = Heartbeat::start(&self.server, &self.nurse, &lease);
        let started = c.post(
            "/api/v1/robot/transfers",
            &self.nurse,
            &json!({"lease_id": lease, "patient_id": patient, "from": {"kind": "chair"}, "to": {"kind": "bed"}}),
        );
        assert_eq!(started.status, 201, "{}", started.text);
        let id = started.json()["transfer_id"]
            .as_i64()
            .expect("a transfer id");
        wait_for(SLOW, "the sling step", || {
            (c.phase(&self.nurse) == "awaiting_sling").then_some(())
        });
        let r = c.post(
            "/api/v1/robot/confirm-sling",
            &self.nurse,
            &json!({ "lease_id": lease }),
        );
        assert_eq!(r.status, 200, "{}", r.text);
        wait_for(SLOW, "the transfer's end", || {
            (c.get(&format!("/api/v1/transfers/{id}"), &self.nurse)
                .json()["outcome"]
                == "completed")
                .then_some(())
        });
        let r = c.post(
            &format!("/api/v1/transfers/{id}/survey"),
            &self.nurse,
            &json!({"starting": "good", "lifting": "acceptable", "steady": "comfortable", "lowering": "good", "overall": "good", "comment": comment}),
        );
        assert_eq!(r.status, 201, "{}", r.text);
        id
    }

    /// Waits until the fleet has acknowledged everything the robot holds.
    fn wait_synced(&self) {
        wait_synced(&self.server, &self.nurse, &self.id, SLOW);
    }
}

/// How many controls that command a robot the page holds (rendered, shown or not).
fn control_count(s: &Session<'_>) -> u64 {
    s.execute(
        "return document.querySelectorAll('[data-control], [data-testid=estop], .controls, [data-testid=take-lease], [data-testid=start-transfer]').length",
        vec![],
    )
    .expect("a script")
    .as_u64()
    .unwrap_or(u64::MAX)
}

#[test]
fn a_reviewer_signs_in_on_the_fleet_and_reads_a_synced_transfer_the_report_and_the_robots() {
    let (chrome, chromedriver) = browser_binaries();
    let pg = PgServer::start();
    let database_url = pg.create_database("fleet");
    let logs = TempDir::new("fleet-web-logs");
    let fleet = FleetServer::start(&database_url, "127.0.0.1:0", logs.path());
    let robot_token = fleet_token(&database_url, "robot", "ward 3 robot", Some("ward3-a"));
    // A second robot, registered, that has never sent anything.
    let _quiet = fleet_token(&database_url, "robot", "ward 5 robot", Some("ward5-b"));
    let reviewer = fleet_token(&database_url, "reviewer", "Quality review", None);
    let robot = Robot::start("ward3-a", &fleet.url(""), &robot_token);
    let id = robot.transfer_with_survey("Smooth lift; a little cold.");
    robot.wait_synced();
    let row = format!("[data-testid=transfer-row-ward3-a-{id}]");

    let driver_dir = TempDir::new("chromedriver");
    let driver = Driver::start(&chromedriver, driver_dir.path());
    let s = driver.session(&chrome);
    s.set_viewport(DESKTOP.0, DESKTOP.1).expect("a viewport");

    // --- sign-in: the fleet's, and a robot's token is no reviewer's -------------------------------
    s.goto(&fleet.url("/")).expect("the page");
    s.wait_text(".signin", "nursebot fleet token create", WAIT);
    s.wait_text(".brand", "nursebot fleet", WAIT);
    assert_eq!(control_count(&s), 0);
    s.sign_in(&robot_token, WAIT);
    s.wait_text("#token-error", "robot token", WAIT);
    s.sign_in(&reviewer, WAIT);

    // --- the history: the synced transfer with its robot, and the robot filter ------------------
    let text = s.wait_text(&row, "Completed", WAIT);
    assert!(text.contains("ward3-a"), "{text}");
    let nav = s.wait_text("#nav", "Robots", WAIT);
    assert!(
        nav.contains("History") && nav.contains("Comfort report"),
        "{nav}"
    );
    assert!(
        !nav.contains("Live") && !nav.contains("New transfer"),
        "{nav}"
    );
    assert_eq!(control_count(&s), 0, "controls on the fleet's history");
    let who = s.wait_text("#who", "Quality review", WAIT);
    assert!(who.contains("reviewer"), "{who}");
    s.wait_present("[data-testid=export-surveys]", WAIT);
    // The other robot has no transfers: choosing it empties the table.
    s.click_when_ready("#f-robot option[value=ward5-b]", WAIT);
    s.click_when_ready("[data-testid=apply-filters]", WAIT);
    s.wait_for("[data-testid=history-empty]", WAIT);
    s.click_when_ready("#f-robot option[value=ward3-a]", WAIT);
    s.click_when_ready("[data-testid=apply-filters]", WAIT);
    s.wait_text(&row, "ward3-a", WAIT);
    s.shot("fleet-history.png");

    // --- the transfer, opened with its robot ---------------------------------------------------
    s.click_when_ready(&format!("[data-testid=open-transfer-ward3-a-{id}]"), WAIT);
    s.wait_text("[data-testid=transfer-outcome]", "Completed", WAIT);
    s.wait_text("[data-testid=transfer-robot]", "ward3-a", WAIT);
    s.wait_text("h1", &format!("Transfer {id} on ward3-a"), WAIT);
    let survey = s.wait_text("[data-testid=survey-answers]", "Acceptable", WAIT);
    assert!(survey.contains("Smooth lift"), "{survey}");
    s.wait_for("[data-testid=stages]", WAIT);
    // The fleet renders no figures: none is asked for.
    assert!(
        s.find("[data-testid=forces-plot]")
            .expect("a query")
            .is_none()
    );
    assert_eq!(
        control_count(&s),
        0,
        "controls on the fleet's transfer page"
    );

    // --- the comfort report, across robots and for one ---------------------------------------------
    s.goto(&fleet.url("/#/report")).expect("navigate");
    s.wait_text("[data-testid=comfort-table]", "1 survey", WAIT);
    s.wait_for("#f-robot", WAIT);
    s.shot("fleet-report.png");
    s.goto(&fleet.url("/#/report?robot=ward5-b"))
        .expect("navigate");
    s.wait_text("[data-testid=comfort-table]", "0 surveys", WAIT);

    // --- the robots: last contact, latest transfer, and the one never heard from -----------------------
    s.goto(&fleet.url("/#/robots")).expect("navigate");
    s.wait_for("[data-testid=robots-table]", WAIT);
    let contact = s.wait_text("[data-testid=robot-contact-ward3-a]", "ago", WAIT);
    let zone = s.time_zone_name();
    assert!(contact.contains(&zone), "no {zone} in {contact}");
    let api = overview_of(&fleet, &reviewer, "ward3-a");
    assert!(
        api["since_contact_s"].as_f64().is_some_and(|s| s < 600.0),
        "{api}"
    );
    // The page shows the time the fleet stored, in the device's time.
    let shown = s
        .execute(
            "return new Date(arguments[0]).toLocaleString(undefined, {year: 'numeric', month: 'short', day: 'numeric', hour: '2-digit', minute: '2-digit', second: '2-digit', timeZoneName: 'short'})",
            vec![api["last_contact_at"].clone()],
        )
        .expect("a script");
    assert!(
        contact.contains(shown.as_str().expect("a time")),
        "{contact} vs {shown}"
    );
    let latest = s.wait_text("[data-testid=robot-latest-ward3-a]", "Completed", WAIT);
    assert!(latest.contains(&format!("Transfer {id}")), "{latest}");
    s.wait_text("[data-testid=robot-contact-ward5-b]", "Never", WAIT);
    assert_eq!(control_count(&s), 0, "controls on the robots page");
    s.shot("fleet-robots.png");
    // A robot's id opens its history.
    s.click_when_ready("[data-testid=robot-history-ward3-a]", WAIT);
    s.wait_text(&row, "Completed", WAIT);
    // Asking for a nurse's screen lands on the history.
    s.goto(&fleet.url("/#/live")).expect("navigate");
    s.wait_for("[data-testid=history-table]", WAIT);
    assert_eq!(control_count(&s), 0, "controls after asking for #/live");
    // No script error and no Content-Security-Policy violation on any screen (the refused
    // sign-in's 403 is the only failed request, and the console says so).
    let console = s.console();
    assert!(
        !console.contains("Uncaught") && !console.contains("Content Security Policy"),
        "the browser's console: {console}"
    );
}
