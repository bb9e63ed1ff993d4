//! The fleet store (issue 16) end to end: a real PostgreSQL started by the test
//! (tests/src/postgres.rs), `nursebot fleet serve` over it, and robots (`nursebot serve` on the
//! simulated robot) that sync their records to it. What the fleet serves must be the union of
//! what the robots hold, row for row, through the faults a ward sees: the fleet server killed,
//! the robot's network gone for a while, PostgreSQL restarted.

use nursebot_server::proto::SetSpeedRequest;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_tests::postgres::PgServer;
use nursebot_tests::{TempDir, TestServer, nursebot_bin, run};
use serde_json::{Value, json};
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How long a test waits for a condition before it fails (a busy shared machine).
const WAIT_LIMIT: Duration = Duration::from_secs(180);
/// Between looks at a condition.
const POLL: Duration = Duration::from_millis(50);

fn wait_for<T>(what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let until = Instant::now() + WAIT_LIMIT;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < until, "timed out waiting for {what}");
        std::thread::sleep(POLL);
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(30)))
        .build()
        .into()
}

/// (status, body text) of a request.
fn call(method: &str, url: &str, token: Option<&str>, body: Option<&[u8]>) -> (u16, String) {
    let mut b = ureq::http::Request::builder().method(method).uri(url);
    if let Some(t) = token {
        b = b.header("Authorization", format!("Bearer {t}"));
    }
    let result = match body {
        Some(body) => agent().run(
            b.header("Content-Type", "application/json")
                .body(body.to_vec())
                .expect("a request"),
        ),
        None => agent().run(b.body(()).expect("a request")),
    };
    match result {
        Ok(mut r) => (
            r.status().as_u16(),
            r.body_mut().read_to_string().unwrap_or_default(),
        ),
        Err(e) => (0, e.to_string()),
    }
}

fn get_json(url: &str, token: &str) -> Value {
    let (status, text) = call("GET", url, Some(token), None);
    assert_eq!(status, 200, "GET {url}: {text}");
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("GET {url}: not JSON ({e}): {text}"))
}

fn post_json(url: &str, token: &str, body: Value) -> (u16, Value) {
    let (status, text) = call("POST", url, Some(token), Some(body.to_string().as_bytes()));
    (status, serde_json::from_str(&text).unwrap_or(Value::Null))
}

/// A running `nursebot fleet serve`.
struct FleetServer {
    child: Option<Child>,
    addr: SocketAddr,
    database_url: String,
    log: std::path::PathBuf,
}

impl FleetServer {
    fn start(database_url: &str, http: &str, log_dir: &Path) -> Self {
        static STARTS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let log = log_dir.join(format!(
            "fleet-{}.log",
            STARTS.fetch_add(1, Ordering::Relaxed)
        ));
        let stderr = std::fs::File::options()
            .create(true)
            .append(true)
            .open(&log)
            .expect("a log file");
        let mut child = Command::new(nursebot_bin())
            .args([
                "fleet",
                "serve",
                "--database-url",
                database_url,
                "--http",
                http,
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("nursebot fleet serve starts");
        let mut lines = BufReader::new(child.stdout.take().expect("stdout")).lines();
        let addr = loop {
            match lines.next() {
                Some(Ok(l)) => {
                    if let Some(a) = l.strip_prefix("nursebot fleet listening: http=") {
                        break a.trim().parse().expect("an address");
                    }
                }
                _ => panic!(
                    "the fleet server exited before listening: {}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                ),
            }
        };
        std::thread::spawn(move || for _ in lines {});
        Self {
            child: Some(child),
            addr,
            database_url: database_url.to_string(),
            log,
        }
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Starts it again on the same address (robots keep their URL).
    fn restart(&mut self, log_dir: &Path) {
        self.kill9();
        let mut again = Self::start(&self.database_url, &self.addr.to_string(), log_dir);
        self.child = again.child.take();
        self.log = again.log.clone();
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for FleetServer {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// `nursebot fleet token create`; the token.
fn fleet_token(database_url: &str, role: &str, name: &str, robot: Option<&str>) -> String {
    let mut args = vec![
        "fleet",
        "token",
        "--database-url",
        database_url,
        "create",
        "--role",
        role,
        "--name",
        name,
    ];
    if let Some(r) = robot {
        args.extend(["--robot", r]);
    }
    let out = run(&args, "");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .last()
        .expect("the token")
        .trim()
        .to_string()
}

/// A robot with a fleet sync, and the tokens its scripted nurse uses.
struct Robot {
    id: String,
    server: TestServer,
    nurse: String,
    reviewer: String,
    patient: i64,
    _dir: TempDir,
}

impl Robot {
    fn start(id: &str, fleet_url: &str, token: &str) -> Self {
        let dir = TempDir::new("fleet-robot");
        let token_file = dir.path().join("fleet.token");
        std::fs::write(&token_file, token).expect("the token file");
        let db = dir.path().join("nursebot.db");
        let server = TestServer::start_with_args(
            dir.path(),
            &db,
            &[
                "--fleet-url".into(),
                fleet_url.into(),
                "--fleet-token-file".into(),
                token_file.into_os_string(),
                "--fleet-robot-id".into(),
                id.into(),
            ],
        );
        let nurse = server.token("nurse", "nurse");
        let reviewer = server.token("reviewer", "reviewer");
        let engineer = server.token("engineer", "engineer");
        set_fastest(&server, &engineer);
        let (status, patient) = post_json(
            &server.url("/api/v1/patients"),
            &nurse,
            json!({"ward_code": "W3-7", "height_mm": 1700, "weight_kg": 70}),
        );
        assert_eq!(status, 201, "{patient}");
        Self {
            id: id.to_string(),
            patient: patient["id"].as_i64().expect("a patient id"),
            server,
            nurse,
            reviewer,
            _dir: dir,
        }
    }

    /// One whole chair-to-bed transfer (and its survey) as fast as the simulated robot goes.
    fn transfer(&self, comment: &str) -> i64 {
        let url = |p: &str| self.server.url(p);
        let (_, lease) = post_json(&url("/api/v1/robot/lease"), &self.nurse, json!({}));
        let lease = lease["lease_id"].as_str().expect("a lease").to_string();
        let stop = Arc::new(AtomicBool::new(false));
        let beat = {
            let (stop, url, token, lease) = (
                stop.clone(),
                url("/api/v1/robot/heartbeat"),
                self.nurse.clone(),
                lease.clone(),
            );
            // The nurse's tablet keeps the lease alive, as it does at the bedside.
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let _ = post_json(&url, &token, json!({ "lease_id": lease }));
                    std::thread::sleep(Duration::from_millis(100));
                }
            })
        };
        let (status, started) = post_json(
            &url("/api/v1/robot/transfers"),
            &self.nurse,
            json!({"lease_id": lease, "patient_id": self.patient, "from": {"kind": "chair"}, "to": {"kind": "bed"}}),
        );
        assert_eq!(status, 201, "{started}");
        let id = started["transfer_id"].as_i64().expect("a transfer id");
        let phase = |want: &str| {
            wait_for(want, || {
                (get_json(&url("/api/v1/robot/state"), &self.nurse)["phase"] == want).then_some(())
            })
        };
        phase("awaiting_sling");
        let (status, r) = post_json(
            &url("/api/v1/robot/confirm-sling"),
            &self.nurse,
            json!({ "lease_id": lease }),
        );
        assert_eq!(status, 200, "{r}");
        phase("completed");
        stop.store(true, Ordering::Relaxed);
        beat.join().expect("the heartbeat thread");
        wait_for("the completed record", || {
            (get_json(&url(&format!("/api/v1/transfers/{id}")), &self.nurse)["outcome"]
                == "completed")
                .then_some(())
        });
        let (status, r) = post_json(
            &url(&format!("/api/v1/transfers/{id}/survey")),
            &self.nurse,
            json!({"starting": "good", "lifting": "acceptable", "steady": "comfortable", "lowering": "good", "overall": "good", "comment": comment}),
        );
        assert_eq!(status, 201, "{r}");
        id
    }

    fn sync(&self) -> Value {
        get_json(&self.server.url("/api/v1/fleet-sync"), &self.nurse)
    }

    /// Waits until the fleet has acknowledged everything this robot holds.
    fn wait_synced(&self) {
        wait_for(&format!("{} to be in sync", self.id), || {
            let s = self.sync();
            (s["backlog_records"] == 0
                && s["backlog_telemetry"] == 0
                && s["backlog_maps"] == 0
                && s["last_error"].is_null()
                && s["last_success_at"].is_string())
            .then_some(())
        });
    }

    /// The robot's own transfer history, each with its robot id, as the fleet lists it.
    fn history(&self) -> Vec<Value> {
        let list = get_json(
            &self.server.url("/api/v1/transfers?limit=500"),
            &self.reviewer,
        );
        list["transfers"]
            .as_array()
            .expect("transfers")
            .iter()
            .map(|t| {
                let mut t = t.clone();
                t["robot"] = json!(self.id);
                t
            })
            .collect()
    }

    /// The robot's surveys CSV rows, each prefixed with its robot id as the fleet's are.
    fn survey_rows(&self) -> Vec<String> {
        let (status, text) = call(
            "GET",
            &self.server.url("/api/v1/surveys.csv"),
            Some(&self.reviewer),
            None,
        );
        assert_eq!(status, 200, "{text}");
        text.lines()
            .skip(1)
            .map(|l| format!("{},{l}", self.id))
            .collect()
    }

    fn comfort(&self) -> Value {
        get_json(&self.server.url("/api/v1/reports/comfort"), &self.reviewer)
    }
}

/// Sets the simulated robot to run as fast as it can.
fn set_fastest(server: &TestServer, engineer: &str) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a runtime");
    rt.block_on(async {
        let mut sim = SimulationClient::connect(server.grpc_url())
            .await
            .expect("gRPC connects");
        let mut req = tonic::Request::new(SetSpeedRequest {
            factor: 0.0,
            as_fast_as_possible: true,
        });
        req.metadata_mut().insert(
            "authorization",
            format!("Bearer {engineer}").parse().expect("metadata"),
        );
        sim.set_speed(req).await.expect("SetSpeed");
    });
}

/// Per-robot row counts of every synced table in the fleet store.
async fn fleet_counts(pool: &sqlx::PgPool, robot: &str) -> Vec<(String, i64)> {
    let mut out = Vec::new();
    for table in [
        "patients",
        "transfers",
        "events",
        "stage_summaries",
        "pressure_summaries",
        "surveys",
        "audit_chain",
        "telemetry",
        "pressure_maps",
    ] {
        let n: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT COUNT(*) FROM {table} WHERE robot_id = $1"
        )))
        .bind(robot)
        .fetch_one(pool)
        .await
        .expect("a count");
        out.push((table.to_string(), n));
    }
    out
}

/// The same counts in a robot's own SQLite (read while it runs: WAL readers do not block it).
async fn robot_counts(db: &Path) -> Vec<(String, i64)> {
    let opts = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .read_only(true);
    let pool = sqlx::SqlitePool::connect_with(opts)
        .await
        .expect("the robot's database");
    let mut out = Vec::new();
    for table in [
        "patients",
        "transfers",
        "events",
        "stage_summaries",
        "pressure_summaries",
        "surveys",
        "audit_chain",
        "telemetry",
        "pressure_maps",
    ] {
        let n: i64 =
            sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT COUNT(*) FROM {table}")))
                .fetch_one(&pool)
                .await
                .expect("a count");
        out.push((table.to_string(), n));
    }
    pool.close().await;
    out
}

fn sorted_by_key(mut v: Vec<Value>) -> Vec<Value> {
    v.sort_by_key(|t| {
        (
            t["robot"].as_str().unwrap_or("").to_string(),
            t["id"].as_i64(),
        )
    });
    v
}

#[test]
fn the_test_postgres_starts_restarts_and_serves_a_database() {
    let pg = PgServer::start();
    let url = pg.create_database("harness");
    assert!(url.ends_with("/harness"), "{url}");
    pg.restart();
    let rt = tokio::runtime::Runtime::new().expect("a runtime");
    rt.block_on(async {
        let pool = sqlx::PgPool::connect(&url)
            .await
            .expect("connects after a restart");
        let (n,): (i64,) = sqlx::query_as("SELECT 40 + 2::bigint")
            .fetch_one(&pool)
            .await
            .expect("a query");
        assert_eq!(n, 42);
        pool.close().await;
    });
}

#[test]
fn three_robots_sync_through_outages_and_the_fleet_holds_their_union_row_for_row() {
    let pg = PgServer::start();
    let database_url = pg.create_database("fleet");
    let logs = TempDir::new("fleet-logs");
    let mut fleet = FleetServer::start(&database_url, "127.0.0.1:0", logs.path());
    let fleet_url = format!("http://{}", fleet.addr);
    let reviewer = fleet_token(&database_url, "reviewer", "ward review", None);
    let robots: Vec<Robot> = ["ward3-a", "ward3-b", "ward5-a"]
        .iter()
        .map(|id| {
            let token = fleet_token(&database_url, "robot", id, Some(id));
            Robot::start(id, &fleet_url, &token)
        })
        .collect();

    // A transfer on each robot while everything is up.
    for r in &robots {
        r.transfer(&format!("first on {}", r.id));
    }
    // The fleet server dies (SIGKILL, possibly mid-batch): the robots' network to it is gone.
    // They go on moving people; their records wait in SQLite.
    fleet.kill9();
    robots[0].transfer("while the fleet was down");
    robots[1].transfer("while the fleet was down, too");
    let down = robots[0].sync();
    assert!(down["last_error"].is_string(), "the outage shows: {down}");
    // The fleet comes back on the same address; the robots catch up from its positions.
    fleet.restart(logs.path());
    // PostgreSQL restarts while the robots push their backlog.
    pg.restart();
    robots[2].transfer("after the restarts");
    for r in &robots {
        r.wait_synced();
    }

    // History: the union of the robots' own, row for row.
    let mut union = Vec::new();
    for r in &robots {
        union.extend(r.history());
    }
    let listed = get_json(&fleet.url("/api/v1/transfers?limit=500"), &reviewer);
    assert_eq!(listed["total"], json!(union.len()), "{listed}");
    let fleet_rows = listed["transfers"].as_array().expect("transfers").clone();
    assert_eq!(sorted_by_key(fleet_rows), sorted_by_key(union));
    // The robot filter gives one robot's own.
    let one = get_json(
        &fleet.url("/api/v1/transfers?robot=ward3-a&limit=500"),
        &reviewer,
    );
    assert_eq!(
        sorted_by_key(one["transfers"].as_array().expect("transfers").clone()),
        sorted_by_key(robots[0].history())
    );

    // Surveys CSV: the robots' rows, each after its robot id.
    let (status, csv) = call(
        "GET",
        &fleet.url("/api/v1/surveys.csv"),
        Some(&reviewer),
        None,
    );
    assert_eq!(status, 200, "{csv}");
    let mut fleet_surveys: Vec<String> = csv.lines().skip(1).map(str::to_string).collect();
    let mut robot_surveys: Vec<String> = robots.iter().flat_map(Robot::survey_rows).collect();
    fleet_surveys.sort();
    robot_surveys.sort();
    assert_eq!(fleet_surveys.len(), 6);
    assert_eq!(fleet_surveys, robot_surveys);

    // The comfort report: the robots' counts added up.
    let fleet_comfort = get_json(&fleet.url("/api/v1/reports/comfort"), &reviewer);
    let reports: Vec<Value> = robots.iter().map(Robot::comfort).collect();
    assert_eq!(
        fleet_comfort["surveys"].as_u64(),
        Some(reports.iter().filter_map(|r| r["surveys"].as_u64()).sum())
    );
    for (i, stage) in fleet_comfort["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .enumerate()
    {
        for level in ["uncomfortable", "acceptable", "good", "comfortable"] {
            let sum: u64 = reports
                .iter()
                .filter_map(|r| r["stages"][i][level].as_u64())
                .sum();
            assert_eq!(stage[level].as_u64(), Some(sum), "{stage} {level}");
        }
    }

    // Every table, robot by robot: nothing missing, nothing twice (the fleet's keys are the
    // robot's, so equal counts mean the same rows).
    let rt = tokio::runtime::Runtime::new().expect("a runtime");
    rt.block_on(async {
        let pool = sqlx::PgPool::connect(&database_url)
            .await
            .expect("the fleet database");
        for r in &robots {
            let fleet_has = fleet_counts(&pool, &r.id).await;
            let robot_has = robot_counts(&r.server.db).await;
            assert_eq!(fleet_has, robot_has, "robot {}", r.id);
            let telemetry = robot_has
                .iter()
                .find(|(t, _)| t == "telemetry")
                .map(|c| c.1);
            assert!(telemetry > Some(0), "telemetry was synced: {robot_has:?}");
        }
        pool.close().await;
    });
    // The fleet page: each robot with its last contact.
    let page = get_json(&fleet.url("/api/v1/fleet/robots"), &reviewer);
    let listed: Vec<&str> = page["robots"]
        .as_array()
        .expect("robots")
        .iter()
        .filter(|r| r["last_contact_at"].is_string())
        .filter_map(|r| r["robot_id"].as_str())
        .collect();
    assert_eq!(
        listed,
        ["ward3-a", "ward3-b", "ward5-a"],
        "{page} {}",
        fleet.log()
    );
}

/// A one-patient batch of robot `robot` after `after` records.
fn patient_batch(robot: &str, after: i64, seq: i64, ward: &str) -> Value {
    json!({
        "robot_id": robot,
        "after": {"records": after, "telemetry": [0, -1], "maps": [0, -1]},
        "records": [{"seq": seq, "table": "patients", "row": {
            "local_id": 1, "ward_code": ward, "height_mm": 1700.0, "weight_kg": 70.0,
            "created_at": "2026-12-01T08:00:00.000Z", "updated_at": "2026-12-01T08:00:00.000Z"
        }}],
    })
}

#[test]
fn bad_pushes_are_refused_and_logged_and_change_nothing_stored() {
    let pg = PgServer::start();
    let database_url = pg.create_database("fleet");
    let logs = TempDir::new("fleet-logs");
    let fleet = FleetServer::start(&database_url, "127.0.0.1:0", logs.path());
    let push = fleet.url("/api/v1/fleet/push");
    let a = fleet_token(&database_url, "robot", "a", Some("robot-a"));
    let _b = fleet_token(&database_url, "robot", "b", Some("robot-b"));
    let reviewer = fleet_token(&database_url, "reviewer", "rev", None);

    let (status, ack) = post_json(&push, &a, patient_batch("robot-a", 0, 1, "W1"));
    assert_eq!(status, 200, "{ack}");
    assert_eq!(ack["positions"]["records"], 1);

    let rt = tokio::runtime::Runtime::new().expect("a runtime");
    let stored = || {
        rt.block_on(async {
            let pool = sqlx::PgPool::connect(&database_url)
                .await
                .expect("the fleet database");
            let rows: Vec<(String, i64, String)> = sqlx::query_as(
                "SELECT robot_id, local_id, ward_code FROM patients ORDER BY robot_id, local_id",
            )
            .fetch_all(&pool)
            .await
            .expect("patients");
            let positions: Vec<(String, i64)> =
                sqlx::query_as("SELECT robot_id, records_position FROM robots ORDER BY robot_id")
                    .fetch_all(&pool)
                    .await
                    .expect("positions");
            pool.close().await;
            (rows, positions)
        })
    };
    let before = stored();
    assert_eq!(before.0, [("robot-a".to_string(), 1, "W1".to_string())]);

    // Another robot's id with robot-a's token.
    let (status, body) = post_json(&push, &a, patient_batch("robot-b", 0, 1, "W9"));
    assert_eq!(status, 403, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("robot_id"),
        "{body}"
    );
    // Malformed: not JSON, an unknown field, records out of order, ragged telemetry columns.
    let (status, text) = call("POST", &push, Some(&a), Some(b"{not json"));
    assert_eq!(status, 400, "{text}");
    let mut extra = patient_batch("robot-a", 1, 2, "W2");
    extra["sneaky"] = json!(true);
    assert_eq!(post_json(&push, &a, extra).0, 400);
    let (status, body) = post_json(&push, &a, patient_batch("robot-a", 1, 1, "W2"));
    assert_eq!(status, 400, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("seq"),
        "{body}"
    );
    let mut ragged = patient_batch("robot-a", 1, 2, "W2");
    ragged["telemetry"] = json!({"transfer_id": [1, 1], "tick": [1], "robot_time_s": [0.0],
        "phase": ["lifting"], "stage": [null], "values": []});
    let (status, body) = post_json(&push, &a, ragged);
    assert_eq!(status, 400, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("telemetry"),
        "{body}"
    );
    // A replay of the first batch, with its row changed: refused with the stored position.
    let (status, body) = post_json(&push, &a, patient_batch("robot-a", 0, 1, "CHANGED"));
    assert_eq!(status, 409, "{body}");
    assert_eq!(body["positions"]["records"], 1);
    assert!(
        body["error"].as_str().unwrap_or("").contains("replayed"),
        "{body}"
    );
    // No token, a reviewer's token.
    assert_eq!(call("POST", &push, None, Some(b"{}")).0, 401);
    assert_eq!(
        post_json(&push, &reviewer, patient_batch("robot-a", 1, 2, "W2")).0,
        403
    );
    // A revoked token.
    let listed = run(
        &["fleet", "token", "--database-url", &database_url, "list"],
        "",
    );
    let id = String::from_utf8_lossy(&listed.stdout)
        .lines()
        .find(|l| l.contains("\trobot-a"))
        .and_then(|l| l.split('\t').next().map(str::to_string))
        .expect("robot-a's token in the list");
    let revoked = run(
        &[
            "fleet",
            "token",
            "--database-url",
            &database_url,
            "revoke",
            &id,
        ],
        "",
    );
    assert!(
        revoked.status.success(),
        "{}",
        String::from_utf8_lossy(&revoked.stderr)
    );
    assert_eq!(
        post_json(&push, &a, patient_batch("robot-a", 1, 2, "W2")).0,
        401
    );

    assert_eq!(stored(), before, "nothing stored changed");
    let log = fleet.log();
    for refusal in [
        "refused a batch for another robot",
        "refused a malformed batch",
        "refused an out-of-order batch",
        "unknown or revoked token",
    ] {
        assert!(log.contains(refusal), "the log says `{refusal}`: {log}");
    }
}
