//! The operator web app in a real headless Chromium, against the real `nursebot serve` on the
//! accelerated simulated robot: a nurse signs in, adds a patient (a height outside the limits is
//! refused next to its field), sees the planner's verdict, takes the lease, starts a transfer,
//! confirms the sling, presses the emergency stop in the middle of the lift and sees the robot
//! held, releases it, completes the transfer and submits the survey; a reviewer then finds the
//! transfer in the history, opens it, sees its force plot and survey, and sees no control buttons
//! anywhere. The main screens are saved to `docs/screenshots/`.

use nursebot_server::proto::SetSpeedRequest;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_tests::webdriver::{Driver, Session, browser_binaries};
use nursebot_tests::{TestServer, repo_root, temp_dir};
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Longest wait for anything the page shows.
const WAIT: Duration = Duration::from_secs(30);
/// The robot's speed for the approach and the end of the transfer (times real time).
const FAST: f64 = 40.0;
/// The robot's speed during the lift, slow enough that a press lands mid-lift (the lift is about
/// 25 s of robot time: about 12 s of wall time at this speed).
const LIFT_SPEED: f64 = 2.0;

fn screenshots() -> PathBuf {
    repo_root().join("docs").join("screenshots")
}

/// Sets the simulated robot's speed over gRPC, as an engineer's script would.
fn set_speed(server: &TestServer, engineer: &str, factor: f64) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a runtime");
    rt.block_on(async {
        let mut sim = SimulationClient::connect(server.grpc_url())
            .await
            .expect("the gRPC listener");
        let mut req = tonic::Request::new(SetSpeedRequest {
            factor,
            as_fast_as_possible: false,
        });
        req.metadata_mut().insert(
            "authorization",
            format!("Bearer {engineer}").parse().expect("ASCII"),
        );
        sim.set_speed(req).await.expect("SetSpeed");
    });
}

/// GET a REST path as JSON.
fn get(server: &TestServer, token: &str, path: &str) -> Value {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(10)))
        .build()
        .into();
    agent
        .get(server.url(path))
        .header("Authorization", format!("Bearer {token}"))
        .call()
        .unwrap_or_else(|e| panic!("GET {path}: {e}"))
        .body_mut()
        .read_json()
        .unwrap_or_else(|e| panic!("GET {path}: {e}"))
}

fn type_into(s: &Session<'_>, css: &str, text: &str) {
    let e = s.wait_for(css, WAIT);
    s.clear(&e).expect("clear");
    s.send_keys(&e, text).expect("type");
}

fn sign_in(s: &Session<'_>, token: &str) {
    type_into(s, "#token", token);
    s.click_when_ready("[data-testid=signin]", WAIT);
}

fn sign_out(s: &Session<'_>) {
    s.click_when_ready("#signout", WAIT);
    s.wait_for("#token", WAIT);
}

/// How many controls that command the robot the page holds (rendered, shown or not).
fn control_count(s: &Session<'_>) -> u64 {
    s.execute(
        "return document.querySelectorAll('[data-control], [data-testid=estop], .controls').length",
        vec![],
    )
    .expect("a script")
    .as_u64()
    .unwrap_or(u64::MAX)
}

/// The width the page needs, px: more than the window means a horizontal scroll bar.
fn page_width(s: &Session<'_>) -> u64 {
    s.execute("return document.documentElement.scrollWidth", vec![])
        .expect("a script")
        .as_u64()
        .unwrap_or(u64::MAX)
}

fn shot(s: &Session<'_>, name: &str) {
    // Let the last frame paint (the charts redraw on animation frames).
    s.execute(
        "return new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r(true))))",
        vec![],
    )
    .ok();
    s.screenshot(&screenshots().join(name))
        .unwrap_or_else(|e| panic!("screenshot {name}: {e}"));
}

#[test]
fn a_nurse_runs_a_transfer_with_an_emergency_stop_and_a_reviewer_reads_it_back() {
    let (chrome, chromedriver) = browser_binaries();
    // Built (if need be) and started before the clock starts: the scenario is what is reported.
    let server = TestServer::start();
    let started = Instant::now();
    let nurse = server.token("nurse", "Ward 3 tablet");
    let reviewer = server.token("reviewer", "Quality review");
    let engineer = server.token("engineer", "sim-speed");
    let driver = Driver::start(&chromedriver, &temp_dir("chromedriver"));
    let s = driver.session(&chrome);

    // --- sign in: the first screen is usable within a second on loopback -------------------
    let asked = Instant::now();
    s.goto(&server.url("/")).expect("the page");
    s.wait_for("#token", WAIT);
    let first_screen = asked.elapsed();
    assert!(
        first_screen < Duration::from_secs(1),
        "the sign-in screen took {first_screen:?}"
    );
    // Nothing but the sign-in form before signing in: no control, no stop without a token.
    assert_eq!(control_count(&s), 0);
    shot(&s, "signin.png");
    // A wrong token is refused next to the field.
    sign_in(&s, "nbt_not_a_token");
    s.wait_text("#token-error", "not valid", WAIT);
    sign_in(&s, &nurse);

    // --- a patient, the surfaces and the planner's verdict -------------------------------------
    s.wait_for("[data-testid=add-patient]", WAIT);
    s.wait_text("#height-hint", "1500", WAIT);
    type_into(&s, "#ward-code", "W3-12");
    type_into(&s, "#height", "1400");
    type_into(&s, "#weight", "62");
    s.click_when_ready("[data-testid=add-patient]", WAIT);
    let refused = s.wait_text("#height-error", "height_mm", WAIT);
    assert!(refused.contains("1500"), "the limit is named: {refused}");
    type_into(&s, "#height", "1650");
    s.click_when_ready("[data-testid=add-patient]", WAIT);
    s.wait_present("input[name=patient]:checked", WAIT);
    s.wait_text("[data-testid=plan-verdict]", "can do this transfer", WAIT);
    // Start needs the lease.
    let start = s.wait_for("[data-testid=start-transfer]", WAIT);
    assert!(
        !s.enabled(&start).expect("enabled"),
        "start before the lease"
    );
    s.click_when_ready("[data-testid=take-lease]", WAIT);
    s.wait_text("[data-testid=lease-status]", "You have control", WAIT);
    // At the smaller tablet size the screen still fits without scrolling sideways.
    s.resize(1024, 768).expect("resize");
    s.wait(WAIT, "the 1024 px layout", |s| {
        Ok((page_width(s) <= 1024).then_some(()))
    });
    s.resize(1280, 800).expect("resize");
    shot(&s, "setup.png");

    // --- the transfer: approach, sling, lift ---------------------------------------------------
    set_speed(&server, &engineer, FAST);
    s.click_when_ready("[data-testid=start-transfer]", WAIT);
    s.wait_for("[data-testid=phase]", WAIT);
    s.wait_text("[data-testid=phase]", "fit the sling", WAIT);
    set_speed(&server, &engineer, LIFT_SPEED);
    s.click_when_ready("[data-testid=confirm-sling]", WAIT);
    s.wait_text("[data-testid=phase]", "Lifting", WAIT);
    // The live views update from the event stream at least ten times a second, and the page
    // does not grow while they do.
    let nodes_before = s
        .execute("return document.getElementsByTagName('*').length", vec![])
        .expect("a script");
    let updates = s
        .execute(
            "const el = document.querySelector('.force-chart .readout');
             let n = 0;
             const o = new MutationObserver(() => n++);
             o.observe(el, { childList: true, characterData: true, subtree: true });
             return new Promise(r => setTimeout(() => { o.disconnect(); r(n); }, 1000));",
            vec![],
        )
        .expect("a script")
        .as_u64()
        .unwrap_or(0);
    assert!(updates >= 10, "{updates} live updates in a second");
    let nodes_after = s
        .execute("return document.getElementsByTagName('*').length", vec![])
        .expect("a script");
    assert_eq!(nodes_before, nodes_after, "the live page grew");
    s.wait(WAIT, "the lift to be under way", |s| {
        let p = s.find("[data-testid=progress]")?;
        let pct: f64 = match p {
            Some(p) => s
                .attribute(&p, "aria-valuenow")?
                .and_then(|v| v.parse().ok())
                .unwrap_or(0.0),
            None => 0.0,
        };
        Ok((pct >= 15.0).then_some(()))
    });
    s.resize(1024, 768).expect("resize");
    s.wait(WAIT, "the 1024 px live layout", |s| {
        Ok((page_width(s) <= 1024).then_some(()))
    });
    s.resize(1280, 800).expect("resize");
    shot(&s, "live.png");

    // --- the emergency stop in the middle of the lift: the robot is held --------------------------
    let mid = get(&server, &nurse, "/api/v1/robot/state");
    assert_eq!(mid["phase"], "lift", "{mid}");
    s.click_when_ready("[data-testid=estop]", WAIT);
    s.wait_text("[data-testid=phase]", "Emergency stop", WAIT);
    s.wait_text(
        "[data-testid=alert-fault]",
        "emergency stop was pressed",
        WAIT,
    );
    let a = get(&server, &nurse, "/api/v1/robot/state");
    std::thread::sleep(Duration::from_millis(300));
    let b = get(&server, &nurse, "/api/v1/robot/state");
    assert_eq!(b["phase"], "emergency_stopped");
    assert_eq!(b["person_in_sling"], true);
    for rod in 0..4 {
        let (x, y) = (
            a["rod_lengths_m"][rod].as_f64().unwrap(),
            b["rod_lengths_m"][rod].as_f64().unwrap(),
        );
        assert!(
            (x - y).abs() < 1e-4,
            "rod {} moved from {x} to {y}",
            rod + 1
        );
    }
    shot(&s, "estop.png");

    // --- release, resume, complete -----------------------------------------------------------------
    s.click_when_ready("[data-testid=release-estop]", WAIT);
    s.wait_text("[data-testid=phase]", "Holding still", WAIT);
    set_speed(&server, &engineer, FAST);
    s.click_when_ready("[data-testid=resume]", WAIT);
    s.wait_text("[data-testid=phase]", "Lifting", WAIT);
    s.wait_for("[data-testid=survey-link]", Duration::from_secs(60));
    s.wait_text("[data-testid=phase]", "Transfer complete", WAIT);
    let transfer_id = get(&server, &nurse, "/api/v1/transfers?limit=1")["transfers"][0]["id"]
        .as_i64()
        .expect("the transfer");

    // --- the comfort survey -------------------------------------------------------------------------
    s.click_when_ready("[data-testid=survey-link]", WAIT);
    s.wait_for("[data-testid=submit-survey]", WAIT);
    let answers = [
        ("starting", "good"),
        ("lifting", "acceptable"),
        ("steady", "comfortable"),
        ("lowering", "good"),
        ("overall", "good"),
    ];
    // Every level is a large target, and the whole survey fits on one screen.
    let smallest = s
        .execute(
            "return Math.min(...[...document.querySelectorAll('.survey .tile label')].map(l => Math.min(l.offsetWidth, l.offsetHeight)))",
            vec![],
        )
        .expect("a script")
        .as_f64()
        .unwrap_or(0.0);
    assert!(smallest >= 48.0, "a survey target is {smallest} px");
    for (stage, level) in answers {
        s.click_when_ready(&format!("label[for={stage}-{level}]"), WAIT);
    }
    type_into(&s, "#comment", "Smooth lift; a little cold.");
    let submit = s.wait_for("[data-testid=submit-survey]", WAIT);
    let bottom = s
        .execute(
            "return [arguments[0].getBoundingClientRect().bottom + window.scrollY, window.innerHeight]",
            vec![submit.arg()],
        )
        .expect("a script");
    assert!(
        bottom[0].as_f64() <= bottom[1].as_f64(),
        "the survey does not fit on one screen: its button ends at {} of {} px",
        bottom[0],
        bottom[1]
    );
    shot(&s, "survey.png");
    s.click(&submit).expect("submit");
    s.wait_text("[data-testid=survey-saved]", "saved", WAIT);
    let stored = get(
        &server,
        &nurse,
        &format!("/api/v1/transfers/{transfer_id}/survey"),
    );
    assert_eq!(stored["lifting"], "acceptable");
    assert_eq!(stored["comment"], "Smooth lift; a little cold.");
    sign_out(&s);

    // --- a reviewer reads it back, and sees no control anywhere -----------------------------------
    sign_in(&s, &reviewer);
    s.wait_for("[data-testid=history-table]", WAIT);
    assert_eq!(control_count(&s), 0, "controls on the reviewer's history");
    let nav = s.wait_text("#nav", "History", WAIT);
    assert!(
        !nav.contains("Live") && !nav.contains("New transfer"),
        "{nav}"
    );
    let row = s.wait_text(
        &format!("[data-testid=transfer-row-{transfer_id}]"),
        "Completed",
        WAIT,
    );
    assert!(row.contains("W3-12"), "{row}");
    // The filters find it, and exclude it.
    s.goto(&server.url("/#/history?outcome=aborted"))
        .expect("navigate");
    s.wait_for("[data-testid=history-empty]", WAIT);
    s.goto(&server.url("/#/history?outcome=completed"))
        .expect("navigate");
    s.wait_for(&format!("[data-testid=transfer-row-{transfer_id}]"), WAIT);
    shot(&s, "history.png");
    s.click_when_ready(&format!("[data-testid=open-transfer-{transfer_id}]"), WAIT);
    s.wait_text("[data-testid=transfer-outcome]", "Completed", WAIT);
    let survey = s.wait_text("[data-testid=survey-answers]", "Acceptable", WAIT);
    for needle in ["Good", "Comfortable", "Smooth lift"] {
        assert!(survey.contains(needle), "{needle} missing from {survey}");
    }
    s.wait_for("[data-testid=forces-plot] svg", WAIT);
    let curves = s
        .execute(
            "return document.querySelectorAll('[data-testid=forces-plot] svg path[data-rod]').length",
            vec![],
        )
        .expect("a script");
    assert_eq!(curves, json!(4), "four rod-force curves");
    let plot = s.wait_text("[data-testid=forces-plot]", "Rod rating", WAIT);
    assert!(plot.contains("Rod force (N)"), "{plot}");
    s.wait_for("[data-testid=pressure-plot] svg", WAIT);
    let faults = s.wait_text("[data-testid=faults]", "emergency stop", WAIT);
    assert!(!faults.is_empty());
    assert_eq!(
        control_count(&s),
        0,
        "controls on the reviewer's transfer page"
    );
    shot(&s, "transfer.png");
    s.execute(
        "document.querySelector('[data-testid=forces-plot]').scrollIntoView({block: 'start'})",
        vec![],
    )
    .expect("scroll");
    shot(&s, "transfer-figures.png");
    s.goto(&server.url("/#/report")).expect("navigate");
    s.wait_for("[data-testid=comfort-plot] svg", WAIT);
    s.wait_text("[data-testid=comfort-plot]", "1 survey", WAIT);
    shot(&s, "report.png");
    // A reviewer who asks for the live screen lands on the history, still without controls.
    s.goto(&server.url("/#/live")).expect("navigate");
    s.wait_for("[data-testid=history-table]", WAIT);
    assert_eq!(control_count(&s), 0, "controls after asking for #/live");

    // Reported, not asserted: speed is for benchmarks, and CI machines vary.
    eprintln!("browser scenario took {:?}", started.elapsed());
}
