//! The operator web app in a real headless Chromium, against the real `nursebot serve` on the
//! accelerated simulated robot: a nurse signs in, adds a patient (a height outside the limits is
//! refused next to its field), sees the planner's verdict, takes the lease, starts a transfer,
//! confirms the sling, presses the emergency stop in the middle of the lift and sees the robot
//! held, releases it, completes the transfer and submits the survey; a reviewer then finds the
//! transfer in the history, opens it, sees its force plot and survey, and sees no control buttons
//! anywhere. It runs at the viewports of real landscape tablets (1280×800 and 1024×768) with the
//! device in a time zone far from UTC: the live screen fits without scrolling at both, its labels
//! are at least 14 px, the body angle's words say what is normal in the stage, and the history
//! shows and filters local times with their zone. The main screens are saved to
//! `target/screenshots/`; `NURSEBOT_WRITE_DOCS=1 cargo test -p nursebot-tests --test browser`
//! refreshes the README's copies in `docs/screenshots/`.

use nursebot_tests::rest::Client;
use nursebot_tests::rpc::set_speed_blocking;
use nursebot_tests::webdriver::{Driver, Session, browser_binaries};
use nursebot_tests::{TempDir, TestServer, wait_for};
use serde_json::{Value, json};
use std::time::{Duration, Instant};

/// Longest wait for anything the page shows.
const WAIT: Duration = Duration::from_secs(30);
/// The robot's speed for the approach and the end of the transfer (times real time).
const FAST: f64 = 40.0;
/// The robot's speed during the lift, slow enough that a press lands mid-lift (the lift is about
/// 25 s of robot time: about 12 s of wall time at this speed).
const LIFT_SPEED: f64 = 2.0;
/// Robot time over which the emergency-stopped robot must not move, s (ours: 30 periods of the
/// 50 Hz stored telemetry, 0.3 s of wall time at `LIFT_SPEED`).
const HELD_S: f64 = 0.6;

/// The tablets' screens, landscape, CSS px: the larger and the smaller the app is made for.
const TABLET: (u32, u32) = (1280, 800);
const SMALL_TABLET: (u32, u32) = (1024, 768);
/// The device's time zone: far from UTC (UTC+13 in December), so a date filter or a time shown
/// in UTC instead of local time shows.
const TIME_ZONE: &str = "Pacific/Auckland";
/// Smallest text on the live screen's gauge and track, px (the arm's-length floor).
const LABEL_MIN_PX: f64 = 14.0;

/// GET a REST path as JSON.
fn get(server: &TestServer, token: &str, path: &str) -> Value {
    let r = Client::new(server).get(path, token);
    assert_eq!(r.status, 200, "GET {path}: {}", r.text);
    r.json()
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

/// The size the page needs and the viewport's, px.
fn page_and_viewport(s: &Session<'_>) -> (u64, u64, u64, u64) {
    let v = s
        .execute(
            "const e = document.documentElement; return [e.scrollWidth, e.scrollHeight, window.innerWidth, window.innerHeight]",
            vec![],
        )
        .expect("a script");
    let n = |i: usize| v[i].as_u64().unwrap_or(u64::MAX);
    (n(0), n(1), n(2), n(3))
}

/// Sets a tablet viewport and waits until the page fits it without scrolling either way.
fn fits_without_scrolling(s: &Session<'_>, (width, height): (u32, u32), what: &str) {
    s.set_viewport(width, height).expect("a viewport");
    let (width, height) = (u64::from(width), u64::from(height));
    let until = Instant::now() + WAIT;
    loop {
        let (w, h, vw, vh) = page_and_viewport(s);
        if vw == width && vh == height && w <= vw && h <= vh {
            return;
        }
        assert!(
            Instant::now() < until,
            "{what} does not fit {width}×{height}: the page needs {w}×{h} px of a {vw}×{vh} viewport"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The smallest rendered font size of the elements matching `css`, px.
fn smallest_font_px(s: &Session<'_>, css: &str) -> f64 {
    s.execute(
        &format!(
            "const all = [...document.querySelectorAll('{css}')].filter(e => e.getClientRects().length);
             return all.length ? Math.min(...all.map(e => parseFloat(getComputedStyle(e).fontSize) * (e.ownerSVGElement ? e.ownerSVGElement.getScreenCTM().a : 1))) : 0;"
        ),
        vec![],
    )
    .expect("a script")
    .as_f64()
    .unwrap_or(0.0)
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
    let driver_dir = TempDir::new("chromedriver");
    let driver = Driver::start(&chromedriver, driver_dir.path());
    let s = driver.session(&chrome);
    s.set_viewport(TABLET.0, TABLET.1)
        .expect("the tablet viewport");
    s.set_time_zone(TIME_ZONE).expect("the device's time zone");

    // --- sign in: the first screen (its time reported) --------------------------------------
    let asked = Instant::now();
    s.goto(&server.url("/")).expect("the page");
    s.wait_for("#token", WAIT);
    // Reported, not asserted (no timed assertions: a machine shared by other builds varies).
    eprintln!("the sign-in screen took {:?}", asked.elapsed());
    // Nothing but the sign-in form before signing in: no control, no stop without a token.
    assert_eq!(control_count(&s), 0);
    s.shot("signin.png");
    // A wrong token is refused next to the field.
    s.sign_in("nbt_not_a_token", WAIT);
    s.wait_text("#token-error", "not valid", WAIT);
    s.sign_in(&nurse, WAIT);

    // --- a patient, the surfaces and the planner's verdict -------------------------------------
    s.wait_for("[data-testid=add-patient]", WAIT);
    s.wait_text("#height-hint", "1500", WAIT);
    s.type_into("#ward-code", "W3-12", WAIT);
    s.type_into("#height", "1400", WAIT);
    s.type_into("#weight", "62", WAIT);
    s.click_when_ready("[data-testid=add-patient]", WAIT);
    let refused = s.wait_text("#height-error", "height_mm", WAIT);
    assert!(refused.contains("1500"), "the limit is named: {refused}");
    s.type_into("#height", "1650", WAIT);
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
    s.set_viewport(SMALL_TABLET.0, SMALL_TABLET.1)
        .expect("a viewport");
    s.wait(WAIT, "the 1024 px layout", |s| {
        Ok((page_width(s) <= u64::from(SMALL_TABLET.0)).then_some(()))
    });
    s.set_viewport(TABLET.0, TABLET.1).expect("a viewport");
    s.shot("setup.png");

    // --- the transfer: approach, sling, lift ---------------------------------------------------
    set_speed_blocking(&server, &engineer, FAST, false);
    s.click_when_ready("[data-testid=start-transfer]", WAIT);
    s.wait_for("[data-testid=phase]", WAIT);
    s.wait_text("[data-testid=phase]", "fit the sling", WAIT);
    set_speed_blocking(&server, &engineer, LIFT_SPEED, false);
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
    // Mid-lift the body angle is below the carry's band on purpose: the words say what is
    // normal in the phase the page shows, never a bare "below the band".
    let said = s
        .execute(
            "return [document.querySelector('[data-testid=phase]').dataset.phase, document.querySelector('[data-testid=gauge-words]').textContent]",
            vec![],
        )
        .expect("a script");
    let (phase, angle_words) = (
        said[0].as_str().unwrap_or_default(),
        said[1].as_str().unwrap_or_default(),
    );
    match phase {
        "lift" => assert!(
            angle_words.starts_with("Normal while lifting")
                || angle_words.contains("carry can begin"),
            "{phase}: {angle_words}"
        ),
        "steady_transport" => assert!(
            angle_words.contains("as it should be while carrying"),
            "{phase}: {angle_words}"
        ),
        _ => assert!(!angle_words.starts_with("Below"), "{phase}: {angle_words}"),
    }
    // The live screen fits both tablets whole: no scrolling to reach the position panel.
    fits_without_scrolling(&s, SMALL_TABLET, "the live screen");
    fits_without_scrolling(&s, TABLET, "the live screen");
    // Its dial and track labels read at arm's length.
    for css in [".gauge-tick", ".track-label", ".gauge text"] {
        let px = smallest_font_px(&s, css);
        assert!(px >= LABEL_MIN_PX, "`{css}` text is {px:.1} px");
    }
    s.shot("live.png");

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
    // Held still: two states at least `HELD_S` of robot time apart (the loop ran in between).
    let a = get(&server, &nurse, "/api/v1/robot/state");
    let a_s = a["robot_time_s"].as_f64().expect("robot_time_s");
    let b = wait_for(WAIT, "the robot time to run on while held", || {
        let b = get(&server, &nurse, "/api/v1/robot/state");
        (b["robot_time_s"].as_f64()? >= a_s + HELD_S).then_some(b)
    });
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
    s.shot("estop.png");

    // --- release, resume, complete -----------------------------------------------------------------
    s.click_when_ready("[data-testid=release-estop]", WAIT);
    s.wait_text("[data-testid=phase]", "Holding still", WAIT);
    set_speed_blocking(&server, &engineer, FAST, false);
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
    s.type_into("#comment", "Smooth lift; a little cold.", WAIT);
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
    s.shot("survey.png");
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
    s.sign_in(&reviewer, WAIT);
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
    let row = s.wait_for(&format!("[data-testid=transfer-row-{transfer_id}]"), WAIT);
    // Times are the device's local time with the zone; the date filters are local dates.
    let zone = s.time_zone_name();
    let row_text = s.text(&row).expect("the row's text");
    assert!(row_text.contains(&zone), "no {zone} in {row_text}");
    let label = s.wait_text("label[for=f-since]", TIME_ZONE, WAIT);
    assert!(label.contains(TIME_ZONE), "{label}");
    let local_day = |days: i64| {
        s.execute(
            "const d = new Date(); d.setDate(d.getDate() + arguments[0]);
             return [d.getFullYear(), String(d.getMonth() + 1).padStart(2, '0'), String(d.getDate()).padStart(2, '0')].join('-')",
            vec![json!(days)],
        )
        .expect("a script")
        .as_str()
        .expect("a date")
        .to_string()
    };
    let (today, yesterday) = (local_day(0), local_day(-1));
    s.goto(&server.url(&format!("/#/history?since={today}&until={today}")))
        .expect("navigate");
    s.wait_for(&format!("[data-testid=transfer-row-{transfer_id}]"), WAIT);
    s.goto(&server.url(&format!("/#/history?until={yesterday}")))
        .expect("navigate");
    s.wait_for("[data-testid=history-empty]", WAIT);
    s.goto(&server.url("/#/history?outcome=completed"))
        .expect("navigate");
    s.wait_for(&format!("[data-testid=transfer-row-{transfer_id}]"), WAIT);
    s.shot("history.png");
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
    // An old transfer's advice to its operator reads as what was said then.
    let advice = s.wait_text("[data-testid=fault-advice]", "told then", WAIT);
    assert!(advice.starts_with("The operator was told then"), "{advice}");
    assert_eq!(
        control_count(&s),
        0,
        "controls on the reviewer's transfer page"
    );
    s.shot("transfer.png");
    s.execute(
        "document.querySelector('[data-testid=forces-plot]').scrollIntoView({block: 'start'})",
        vec![],
    )
    .expect("scroll");
    s.shot("transfer-figures.png");
    s.goto(&server.url("/#/report")).expect("navigate");
    s.wait_for("[data-testid=comfort-plot] svg", WAIT);
    s.wait_text("[data-testid=comfort-plot]", "1 survey", WAIT);
    s.shot("report.png");
    // A reviewer who asks for the live screen lands on the history, still without controls.
    s.goto(&server.url("/#/live")).expect("navigate");
    s.wait_for("[data-testid=history-table]", WAIT);
    assert_eq!(control_count(&s), 0, "controls after asking for #/live");

    // Reported, not asserted: speed is for benchmarks, and CI machines vary.
    eprintln!("browser scenario took {:?}", started.elapsed());
}
