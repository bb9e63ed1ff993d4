//! The fleet store (issue 16) end to end: a real PostgreSQL started by the test
//! (tests/src/postgres.rs), `nursebot fleet serve` over it, and robots (`nursebot serve` on the
//! simulated robot) that sync their records to it. What the fleet serves must be the union of
//! what the robots hold, row for row, through the faults a ward sees: the fleet server killed,
//! the robot's network gone for a while, PostgreSQL restarted. Robots push over HTTPS to a
//! fleet whose certificate they trust, and to no other.

use nursebot_tests::fleet::{
    FleetServer, fleet_token, start_syncing_robot, sync_status, wait_synced,
};
use nursebot_tests::postgres::PgServer;
use nursebot_tests::rest::Heartbeat;
use nursebot_tests::rpc::set_speed_blocking;
use nursebot_tests::{TempDir, TestServer, nursebot_bin, run, self_signed};
use serde_json::{Value, json};
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How long a test waits for a condition before it fails (a busy shared machine).
const WAIT_LIMIT: Duration = Duration::from_secs(180);
/// Between looks at a condition.
const POLL: Duration = Duration::from_millis(50);

fn wait_for<T>(what: &str, f: impl FnMut() -> Option<T>) -> T {
    nursebot_tests::wait_for(WAIT_LIMIT, what, f)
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

/// A robot with a fleet sync, and the tokens its scripted nurse uses.
struct Robot {
    id: String,
    server: TestServer,
    nurse: String,
    reviewer: String,
    engineer: String,
    patient: i64,
    /// The `serve` flags that point it at the fleet (kept for a restart).
    fleet_args: Vec<String>,
    _dir: TempDir,
}

impl Robot {
    fn start(id: &str, fleet_url: &str, token: &str) -> Self {
        Self::start_trusting(id, fleet_url, token, None)
    }

    /// A robot whose `--fleet-ca` is `fleet_ca` (for an https:// fleet).
    fn start_trusting(id: &str, fleet_url: &str, token: &str, fleet_ca: Option<&Path>) -> Self {
        let dir = TempDir::new("fleet-robot");
        let (server, fleet_args) = start_syncing_robot(&dir, id, fleet_url, token, fleet_ca);
        let nurse = server.token("nurse", "nurse");
        let reviewer = server.token("reviewer", "reviewer");
        let engineer = server.token("engineer", "engineer");
        set_speed_blocking(&server, &engineer, 0.0, true);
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
            engineer,
            fleet_args,
            _dir: dir,
        }
    }

    /// Starts the robot's server again (after `server.kill9()`) on its database with the same
    /// fleet settings.
    fn restart(&mut self) {
        let args: Vec<&str> = self.fleet_args.iter().map(String::as_str).collect();
        self.server = self.server.restart_with(&args);
        set_speed_blocking(&self.server, &self.engineer, 0.0, true);
    }

    /// One whole chair-to-bed transfer and its survey, as fast as the simulated robot goes.
    fn transfer(&self, comment: &str) -> i64 {
        let id = self.transfer_only();
        self.survey(id, comment);
        id
    }

    /// One whole chair-to-bed transfer, without its survey.
    fn transfer_only(&self) -> i64 {
        let url = |p: &str| self.server.url(p);
        let (_, lease) = post_json(&url("/api/v1/robot/lease"), &self.nurse, json!({}));
        let lease = lease["lease_id"].as_str().expect("a lease").to_string();
        // The nurse's tablet keeps the lease alive, as it does at the bedside.
        let beat = Heartbeat::start(&self.server, &self.nurse, &lease);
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
        drop(beat);
        wait_for("the completed record", || {
            (get_json(&url(&format!("/api/v1/transfers/{id}")), &self.nurse)["outcome"]
                == "completed")
                .then_some(())
        });
        id
    }

    /// The nurse's survey of a finished transfer.
    fn survey(&self, id: i64, comment: &str) {
        let (status, r) = post_json(
            &self.server.url(&format!("/api/v1/transfers/{id}/survey")),
            &self.nurse,
            json!({"starting": "good", "lifting": "acceptable", "steady": "comfortable", "lowering": "good", "overall": "good", "comment": comment}),
        );
        assert_eq!(status, 201, "{r}");
    }

    /// The sync's status in the robot's state (the nurse's tablet reads the same).
    fn sync(&self) -> Value {
        sync_status(&self.server, &self.nurse)
    }

    /// Waits until the fleet has acknowledged everything this robot holds.
    fn wait_synced(&self) {
        wait_synced(&self.server, &self.nurse, &self.id, WAIT_LIMIT);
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

/// Every synced table with its key on the robot and on the fleet (besides the robot's id).
const SYNCED_KEYS: [(&str, &str, &str); 9] = [
    ("patients", "id", "local_id"),
    ("transfers", "id", "local_id"),
    ("events", "id", "local_id"),
    (
        "stage_summaries",
        "transfer_id || ':' || stage",
        "transfer_id || ':' || stage",
    ),
    (
        "pressure_summaries",
        "transfer_id || ':' || survey_stage",
        "transfer_id || ':' || survey_stage",
    ),
    ("surveys", "transfer_id", "transfer_id"),
    ("audit_chain", "seq", "seq"),
    (
        "telemetry",
        "transfer_id || ':' || tick",
        "transfer_id || ':' || tick",
    ),
    (
        "pressure_maps",
        "transfer_id || ':' || tick",
        "transfer_id || ':' || tick",
    ),
];

/// Per table, the sorted keys of one robot's rows in the fleet store (a key stored twice would
/// show twice).
async fn fleet_keys(pool: &sqlx::PgPool, robot: &str) -> Vec<(String, Vec<String>)> {
    let mut out = Vec::new();
    for (table, _, key) in SYNCED_KEYS {
        let mut keys: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT ({key})::text FROM {table} WHERE robot_id = $1"
        )))
        .bind(robot)
        .fetch_all(pool)
        .await
        .expect("the fleet's keys");
        keys.sort();
        out.push((table.to_string(), keys));
    }
    out
}

/// The same in a robot's own SQLite (read while it runs: WAL readers do not block it).
async fn robot_keys(db: &Path) -> Vec<(String, Vec<String>)> {
    let opts = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .read_only(true);
    let pool = sqlx::SqlitePool::connect_with(opts)
        .await
        .expect("the robot's database");
    let mut out = Vec::new();
    for (table, key, _) in SYNCED_KEYS {
        let mut keys: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT CAST({key} AS TEXT) FROM {table}"
        )))
        .fetch_all(&pool)
        .await
        .expect("the robot's keys");
        keys.sort();
        out.push((table.to_string(), keys));
    }
    pool.close().await;
    out
}

/// Waits until the fleet store holds exactly the robots' rows, table by table (nothing missing,
/// nothing twice), and until each robot's sync says it is up to date; fails with the difference.
fn wait_fleet_holds_exactly(rt: &tokio::runtime::Runtime, database_url: &str, robots: &[&Robot]) {
    rt.block_on(async {
        let pool = sqlx::PgPool::connect(database_url)
            .await
            .expect("the fleet database");
        for r in robots {
            let until = Instant::now() + WAIT_LIMIT;
            loop {
                let fleet_has = fleet_keys(&pool, &r.id).await;
                let robot_has = robot_keys(&r.server.db).await;
                if fleet_has == robot_has {
                    let telemetry = robot_has.iter().find(|(t, _)| t == "telemetry");
                    assert!(
                        telemetry.is_some_and(|(_, k)| !k.is_empty()),
                        "telemetry was recorded and synced"
                    );
                    break;
                }
                if Instant::now() >= until {
                    for ((table, fleet), (_, robot)) in fleet_has.iter().zip(&robot_has) {
                        let missing: Vec<_> = robot.iter().filter(|k| !fleet.contains(k)).collect();
                        let mut once = fleet.clone();
                        once.dedup();
                        assert!(
                            missing.is_empty()
                                && once.len() == fleet.len()
                                && fleet.len() == robot.len(),
                            "robot {}: table {table}: {} on the robot, {} on the fleet; missing {:?}",
                            r.id,
                            robot.len(),
                            fleet.len(),
                            missing.iter().take(20).collect::<Vec<_>>()
                        );
                    }
                    panic!("robot {}: the fleet's keys differ", r.id);
                }
                tokio::time::sleep(POLL).await;
            }
        }
        pool.close().await;
    });
    for r in robots {
        r.wait_synced();
    }
}

/// The fleet's review API against the robots' own, row for row: the history (all, and each
/// robot's with `robot=`), every transfer's detail, the surveys CSV and the comfort report.
fn assert_fleet_review_is_the_union(fleet: &FleetServer, reviewer: &str, robots: &[&Robot]) {
    let mut union = Vec::new();
    for r in robots {
        union.extend(r.history());
    }
    let listed = fleet.get("/api/v1/transfers?limit=500", reviewer);
    assert_eq!(listed["total"], json!(union.len()), "{listed}");
    let fleet_rows = listed["transfers"].as_array().expect("transfers").clone();
    assert_eq!(sorted_by_key(fleet_rows), sorted_by_key(union));
    for r in robots {
        let one = fleet.get(
            &format!("/api/v1/transfers?robot={}&limit=500", r.id),
            reviewer,
        );
        let own = r.history();
        assert_eq!(
            sorted_by_key(one["transfers"].as_array().expect("transfers").clone()),
            sorted_by_key(own.clone())
        );
        // Each transfer's detail (summaries, faults, phases, gaps, survey) as the robot has it.
        for t in &own {
            let id = t["id"].as_i64().expect("an id");
            let mut want = get_json(
                &r.server.url(&format!("/api/v1/transfers/{id}")),
                &r.reviewer,
            );
            want["robot"] = json!(r.id);
            let got = fleet.get(&format!("/api/v1/transfers/{id}?robot={}", r.id), reviewer);
            assert_eq!(got, want, "transfer {id} of {}", r.id);
        }
    }

    // Surveys CSV: the robots' rows, each after its robot id.
    let (status, csv) = call(
        "GET",
        &fleet.url("/api/v1/surveys.csv"),
        Some(reviewer),
        None,
    );
    assert_eq!(
        status,
        200,
        "{csv}\nthe fleet server logged:\n{}",
        fleet.log()
    );
    let mut fleet_surveys: Vec<String> = csv.lines().skip(1).map(str::to_string).collect();
    let mut robot_surveys: Vec<String> = robots.iter().flat_map(|r| r.survey_rows()).collect();
    fleet_surveys.sort();
    robot_surveys.sort();
    assert_eq!(fleet_surveys, robot_surveys);

    // The comfort report: per stage, the robots' counts added up, and the share from them.
    let fleet_comfort = fleet.get("/api/v1/reports/comfort", reviewer);
    let reports: Vec<Value> = robots.iter().map(|r| r.comfort()).collect();
    let surveys: u64 = reports.iter().filter_map(|r| r["surveys"].as_u64()).sum();
    assert_eq!(fleet_comfort["surveys"].as_u64(), Some(surveys));
    let stages = fleet_comfort["stages"].as_array().expect("stages");
    assert_eq!(stages.len(), 5, "{fleet_comfort}");
    for (i, stage) in stages.iter().enumerate() {
        let mut want = json!({ "stage": reports[0]["stages"][i]["stage"] });
        for level in ["uncomfortable", "acceptable", "good", "comfortable"] {
            let sum: u64 = reports
                .iter()
                .filter_map(|r| r["stages"][i][level].as_u64())
                .sum();
            want[level] = json!(sum);
        }
        let good = want["good"].as_u64().unwrap_or(0) + want["comfortable"].as_u64().unwrap_or(0);
        want["good_or_comfortable_share"] = json!(if surveys == 0 {
            0.0
        } else {
            good as f64 / surveys as f64
        });
        assert_eq!(stage, &want, "stage {i}");
    }
}

/// A transaction of the test's own that has inserted (and not committed) the fleet's survey
/// row of one robot's transfer: PostgreSQL makes any other insert of that key wait until this
/// one commits or rolls back, so the robot's push carrying that survey stops inside the fleet's
/// ingest transaction, after the rows before it in the batch: a batch held mid-way on purpose.
struct HeldBatch {
    conn: Option<sqlx::PgConnection>,
}

impl HeldBatch {
    async fn hold(database_url: &str, robot: &str, transfer_id: i64) -> Self {
        use sqlx::Connection;
        let mut conn = sqlx::PgConnection::connect(database_url)
            .await
            .expect("the fleet database");
        sqlx::query("BEGIN")
            .execute(&mut conn)
            .await
            .expect("BEGIN");
        sqlx::query(
            "INSERT INTO surveys (robot_id, transfer_id, starting, lifting, steady, lowering, \
             overall, comment, submitted_at) VALUES ($1, $2, 'good', 'good', 'good', 'good', \
             'good', 'the test holds this key', '2026-01-01T00:00:00.000Z')",
        )
        .bind(robot)
        .bind(transfer_id)
        .execute(&mut conn)
        .await
        .expect("the held survey row");
        Self { conn: Some(conn) }
    }

    /// Waits until some other session (the fleet's ingest) waits on the held key.
    async fn wait_for_a_waiting_batch(database_url: &str) {
        let pool = sqlx::PgPool::connect(database_url)
            .await
            .expect("the fleet database");
        let until = Instant::now() + WAIT_LIMIT;
        loop {
            let waiting: i64 = sqlx::query_scalar(
                "SELECT COUNT(*) FROM pg_stat_activity WHERE datname = current_database() \
                 AND wait_event_type = 'Lock'",
            )
            .fetch_one(&pool)
            .await
            .expect("pg_stat_activity");
            if waiting > 0 {
                break;
            }
            assert!(Instant::now() < until, "timed out waiting for a held batch");
            tokio::time::sleep(POLL).await;
        }
        pool.close().await;
    }

    /// Rolls the held row back: the waiting batch goes on (or fails, if its session is gone).
    async fn release(mut self) {
        if let Some(mut conn) = self.conn.take() {
            // After a PostgreSQL restart the session is gone, and its row with it.
            let _ = sqlx::query("ROLLBACK").execute(&mut conn).await;
        }
    }
}

/// A TCP relay between a robot and the fleet server that the test can cut (every open
/// connection closed, new ones closed as soon as accepted: the fleet unreachable) and restore.
struct Relay {
    addr: SocketAddr,
    cut: Arc<AtomicBool>,
    open: Arc<std::sync::Mutex<Vec<std::net::TcpStream>>>,
}

impl Relay {
    fn start(upstream: SocketAddr) -> Self {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a relay port");
        let addr = listener.local_addr().expect("the relay's address");
        let cut = Arc::new(AtomicBool::new(false));
        let open = Arc::new(std::sync::Mutex::new(Vec::new()));
        let (cut2, open2) = (cut.clone(), open.clone());
        std::thread::spawn(move || {
            for client in listener.incoming() {
                let Ok(client) = client else { continue };
                if cut2.load(Ordering::SeqCst) {
                    let _ = client.shutdown(std::net::Shutdown::Both);
                    continue;
                }
                let Ok(server) = std::net::TcpStream::connect(upstream) else {
                    let _ = client.shutdown(std::net::Shutdown::Both);
                    continue;
                };
                let pipe = |mut from: std::net::TcpStream, mut to: std::net::TcpStream| {
                    std::thread::spawn(move || {
                        let _ = std::io::copy(&mut from, &mut to);
                        let _ = to.shutdown(std::net::Shutdown::Both);
                    });
                };
                if let (Ok(c2), Ok(s2)) = (client.try_clone(), server.try_clone()) {
                    if let Ok(mut o) = open2.lock() {
                        o.extend(client.try_clone().ok());
                        o.extend(server.try_clone().ok());
                    }
                    pipe(client, s2);
                    pipe(server, c2);
                }
            }
        });
        Self { addr, cut, open }
    }

    /// The robot's network to the fleet is gone: open connections are closed, new ones refused.
    fn cut(&self) {
        self.cut.store(true, Ordering::SeqCst);
        if let Ok(mut o) = self.open.lock() {
            for c in o.drain(..) {
                let _ = c.shutdown(std::net::Shutdown::Both);
            }
        }
    }

    fn restore(&self) {
        self.cut.store(false, Ordering::SeqCst);
    }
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
fn a_fleet_server_started_before_its_database_waits_for_it() {
    let pg = PgServer::start();
    let database_url = pg.create_database("fleet");
    pg.stop();
    // The binary first (the harness may build it), so that the wait below is the server's own.
    nursebot_bin();
    let logs = TempDir::new("fleet-logs");
    // The database comes up a while after the server: as a service manager may start them.
    let starter = {
        let dir = logs.path().to_path_buf();
        std::thread::spawn(move || {
            wait_for("the fleet server's first failed try", || {
                let logged = std::fs::read_dir(&dir).ok()?.flatten().any(|f| {
                    std::fs::read_to_string(f.path()).is_ok_and(|t| t.contains("not reachable yet"))
                });
                logged.then_some(())
            });
            pg
        })
    };
    let (tx, rx) = std::sync::mpsc::channel();
    let url = database_url.clone();
    let dir = logs.path().to_path_buf();
    std::thread::spawn(move || {
        let _ = tx.send(FleetServer::start(&url, "127.0.0.1:0", &dir));
    });
    let pg = starter.join().expect("the starter thread");
    pg.start_again();
    let fleet = rx
        .recv_timeout(WAIT_LIMIT)
        .expect("the fleet server listens once its database is up");
    let reviewer = fleet_token(&database_url, "reviewer", "ward review", None);
    let page = fleet.get("/api/v1/transfers", &reviewer);
    assert_eq!(page["total"], json!(0), "{page}");
    drop(pg);
}

#[test]
fn review_reads_right_after_postgres_restarts_answer_and_never_fail() {
    let pg = PgServer::start();
    let database_url = pg.create_database("fleet");
    let logs = TempDir::new("fleet-logs");
    let fleet = FleetServer::start(&database_url, "127.0.0.1:0", logs.path());
    let reviewer = fleet_token(&database_url, "reviewer", "ward review", None);
    let routes = [
        "/api/v1/transfers",
        "/api/v1/transfers?robot=ward3-a",
        "/api/v1/reports/comfort",
        "/api/v1/fleet/robots",
    ];
    // Several times, so that the pool holds sessions the restart will cut.
    for _ in 0..3 {
        for r in routes {
            fleet.get(r, &reviewer);
        }
    }
    for round in 0..3 {
        pg.restart();
        for r in routes {
            let answer = fleet.get(r, &reviewer);
            assert!(answer.is_object(), "round {round}, {r}: {answer}");
        }
    }
}

#[test]
fn three_robots_sync_through_outages_and_the_fleet_holds_their_union_row_for_row() {
    let pg = PgServer::start();
    let database_url = pg.create_database("fleet");
    let logs = TempDir::new("fleet-logs");
    let mut fleet = FleetServer::start(&database_url, "127.0.0.1:0", logs.path());
    let fleet_url = format!("http://{}", fleet.addr());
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

    let rt = tokio::runtime::Runtime::new().expect("a runtime");
    let all: Vec<&Robot> = robots.iter().collect();
    wait_fleet_holds_exactly(&rt, &database_url, &all);
    assert_fleet_review_is_the_union(&fleet, &reviewer, &all);
    assert_eq!(
        robots.iter().map(|r| r.survey_rows().len()).sum::<usize>(),
        6,
        "every survey on the robots"
    );
    // The fleet page: each robot with its last contact.
    let page = fleet.get("/api/v1/fleet/robots", &reviewer);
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

/// A fleet server on a fresh test PostgreSQL, a reviewer's token, and one robot syncing to it
/// (through a relay the test can cut, when asked).
struct OneRobotFleet {
    robot: Robot,
    relay: Option<Relay>,
    reviewer: String,
    fleet: FleetServer,
    logs: TempDir,
    database_url: String,
    rt: tokio::runtime::Runtime,
    pg: PgServer,
}

impl OneRobotFleet {
    fn start(through_a_relay: bool) -> Self {
        let pg = PgServer::start();
        let database_url = pg.create_database("fleet");
        let logs = TempDir::new("fleet-logs");
        let fleet = FleetServer::start(&database_url, "127.0.0.1:0", logs.path());
        let reviewer = fleet_token(&database_url, "reviewer", "ward review", None);
        let token = fleet_token(&database_url, "robot", "ward3-a", Some("ward3-a"));
        let relay = through_a_relay.then(|| Relay::start(fleet.addr()));
        let addr = relay.as_ref().map_or(fleet.addr(), |r| r.addr);
        let robot = Robot::start("ward3-a", &format!("http://{addr}"), &token);
        Self {
            robot,
            relay,
            reviewer,
            fleet,
            logs,
            database_url,
            rt: tokio::runtime::Runtime::new().expect("a runtime"),
            pg,
        }
    }

    /// A transfer with its survey, then a transfer whose survey's push the fleet holds mid-batch
    /// (see [`HeldBatch`]); returns when that push waits inside the fleet's transaction.
    fn sync_held_mid_batch(&self) -> HeldBatch {
        self.robot.transfer("before the fault");
        let id = self.robot.transfer_only();
        wait_fleet_holds_exactly(&self.rt, &self.database_url, &[&self.robot]);
        let held = self
            .rt
            .block_on(HeldBatch::hold(&self.database_url, &self.robot.id, id));
        self.robot.survey(id, "its push is held mid-batch");
        self.rt
            .block_on(HeldBatch::wait_for_a_waiting_batch(&self.database_url));
        held
    }

    /// Waits for the fleet to catch up and checks it against the robot, row for row.
    fn assert_fleet_holds_the_robots_records(&self) {
        wait_fleet_holds_exactly(&self.rt, &self.database_url, &[&self.robot]);
        assert_fleet_review_is_the_union(&self.fleet, &self.reviewer, &[&self.robot]);
    }

    /// Waits until the robot's sync shows that the fleet cannot be reached, with a backlog.
    fn wait_outage_shows(&self) {
        wait_for("the outage in the robot's sync status", || {
            let s = self.robot.sync();
            (s["last_error"].is_string() && s["backlog_records"].as_i64() > Some(0)).then_some(())
        });
    }
}

#[test]
fn a_robot_sigkilled_mid_sync_resumes_and_the_fleet_holds_each_record_once() {
    let mut f = OneRobotFleet::start(false);
    let held = f.sync_held_mid_batch();
    // The robot dies while its push is inside the fleet's transaction; the push then completes
    // or not, and the robot never hears which.
    f.robot.server.kill9();
    f.rt.block_on(held.release());
    f.robot.restart();
    f.robot.transfer("after the robot's restart");
    f.assert_fleet_holds_the_robots_records();
}

#[test]
fn the_fleet_server_sigkilled_mid_batch_loses_nothing_and_stores_nothing_twice() {
    let mut f = OneRobotFleet::start(false);
    let held = f.sync_held_mid_batch();
    // The fleet server dies with the batch half written in its transaction.
    f.fleet.kill9();
    f.rt.block_on(held.release());
    // The robot goes on moving people while the fleet is gone.
    f.robot.transfer("while the fleet server was down");
    f.wait_outage_shows();
    f.fleet.restart(f.logs.path());
    f.robot.transfer("after the fleet's restart");
    f.assert_fleet_holds_the_robots_records();
}

#[test]
fn postgres_restarted_mid_sync_loses_nothing_and_stores_nothing_twice() {
    let f = OneRobotFleet::start(false);
    let held = f.sync_held_mid_batch();
    // PostgreSQL stops (its sessions cut, the held one and the batch's with them) and starts
    // again while the robot keeps pushing.
    f.pg.restart();
    f.rt.block_on(held.release());
    f.robot.transfer("after PostgreSQL's restart");
    f.assert_fleet_holds_the_robots_records();
}

#[test]
fn a_robots_network_cut_mid_push_then_restored_loses_nothing_and_stores_nothing_twice() {
    let f = OneRobotFleet::start(true);
    let relay = f.relay.as_ref().expect("the relay");
    let held = f.sync_held_mid_batch();
    // The network goes while the push is in the fleet: the fleet may store the batch, but its
    // answer never reaches the robot.
    relay.cut();
    f.rt.block_on(held.release());
    // The robot goes on with its work, offline.
    f.robot.transfer("while the network was cut");
    f.robot.transfer("while the network was cut, again");
    f.wait_outage_shows();
    relay.restore();
    f.assert_fleet_holds_the_robots_records();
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

/// A client that trusts exactly the certificate in `ca` (the fleet's self-signed one).
fn trusting_agent(ca: &Path) -> ureq::Agent {
    use ureq::tls::{Certificate, RootCerts, TlsConfig, TlsProvider};
    let pem = std::fs::read(ca).expect("the certificate file");
    let tls = TlsConfig::builder()
        .provider(TlsProvider::Rustls)
        .unversioned_rustls_crypto_provider(nursebot_server::tls::ring_provider())
        .root_certs(RootCerts::new_with_certs(&[
            Certificate::from_pem(&pem).expect("a PEM certificate")
        ]))
        .build();
    ureq::Agent::config_builder()
        .tls_config(tls)
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(30)))
        .build()
        .into()
}

/// The robot's state over gRPC (the nurse's token), as a tablet or the fleet page's robot reads it.
fn grpc_state(rt: &tokio::runtime::Runtime, robot: &Robot) -> nursebot_server::proto::RobotState {
    rt.block_on(async {
        let mut c = nursebot_tests::rpc::clients(&robot.server, &robot.nurse).await;
        nursebot_tests::rpc::state(&mut c.control).await
    })
}

#[test]
fn robots_push_over_https_only_to_a_fleet_whose_certificate_they_trust() {
    let pg = PgServer::start();
    let database_url = pg.create_database("fleet");
    let logs = TempDir::new("fleet-logs");
    let certs = TempDir::new("fleet-certs");
    let (cert, key) = self_signed(certs.path(), "fleet");
    let (other_cert, _) = self_signed(certs.path(), "other");

    // Plain HTTP on a network address is refused, and so is half a TLS pair, naming the flags.
    let refused = run(
        &[
            "fleet",
            "serve",
            "--database-url",
            &database_url,
            "--http",
            "0.0.0.0:0",
        ],
        "",
    );
    let said = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "{said}");
    assert!(
        said.contains("--tls-cert") && said.contains("--insecure-http"),
        "{said}"
    );
    let half = run(
        &[
            "fleet",
            "serve",
            "--database-url",
            &database_url,
            "--tls-cert",
            cert.to_str().expect("a UTF-8 path"),
        ],
        "",
    );
    let said = String::from_utf8_lossy(&half.stderr);
    assert!(
        !half.status.success() && said.contains("--tls-key"),
        "{said}"
    );

    let tls_args: Vec<String> = vec![
        "--tls-cert".into(),
        cert.to_str().expect("a UTF-8 path").into(),
        "--tls-key".into(),
        key.to_str().expect("a UTF-8 path").into(),
    ];
    let fleet = FleetServer::start_with(&database_url, "127.0.0.1:0", logs.path(), &tls_args);
    let fleet_url = fleet.url("");
    assert!(fleet_url.starts_with("https://127.0.0.1:"), "{fleet_url}");
    // Plain HTTP to the TLS port gets no answer.
    let (status, _) = call(
        "GET",
        &format!("http://{}/healthz", fleet.addr()),
        None,
        None,
    );
    assert_eq!(status, 0, "plain HTTP is not served");
    let reviewer = fleet_token(&database_url, "reviewer", "ward review", None);
    let trusting = Robot::start_trusting(
        "ward3-a",
        &fleet_url,
        &fleet_token(&database_url, "robot", "ward3-a", Some("ward3-a")),
        Some(&cert),
    );
    let distrusting = Robot::start_trusting(
        "ward3-b",
        &fleet_url,
        &fleet_token(&database_url, "robot", "ward3-b", Some("ward3-b")),
        Some(&other_cert),
    );
    trusting.transfer("synced over HTTPS");
    distrusting.transfer("its fleet's certificate is not the one it trusts");

    // The trusting robot's records reach the fleet whole, and read back over HTTPS.
    let rt = tokio::runtime::Runtime::new().expect("a runtime");
    wait_fleet_holds_exactly(&rt, &database_url, &[&trusting]);
    let https = trusting_agent(&cert);
    let mut r = https
        .get(fleet.url("/api/v1/transfers?robot=ward3-a"))
        .header("Authorization", format!("Bearer {reviewer}"))
        .call()
        .expect("the history over HTTPS");
    assert_eq!(r.status().as_u16(), 200);
    let listed: Value = r.body_mut().read_json().expect("JSON");
    assert_eq!(listed["total"], json!(1), "{listed}");

    // The robot that does not trust the fleet's certificate sends nothing and says why; its
    // records wait in its own database.
    let status = wait_for("the distrust in ward3-b's sync status", || {
        let s = distrusting.sync();
        s["last_error"]
            .as_str()
            .is_some_and(|e| e.contains("not trusted"))
            .then_some(s)
    });
    assert!(status["backlog_records"].as_i64() > Some(0), "{status}");
    assert!(status["last_success_at"].is_null(), "{status}");
    rt.block_on(async {
        let pool = sqlx::PgPool::connect(&database_url)
            .await
            .expect("the fleet database");
        for (table, keys) in fleet_keys(&pool, "ward3-b").await {
            assert!(
                keys.is_empty(),
                "ward3-b sent nothing, yet {table} has {keys:?}"
            );
        }
        let (contact, records): (Option<String>, i64) = sqlx::query_as(
            "SELECT last_contact_at::text, records_position FROM robots WHERE robot_id = 'ward3-b'",
        )
        .fetch_one(&pool)
        .await
        .expect("ward3-b is registered");
        assert_eq!((contact, records), (None, 0), "no contact from ward3-b");
        pool.close().await;
    });

    // The same status in the gRPC RobotState.
    let synced = grpc_state(&rt, &trusting)
        .fleet_sync
        .expect("a fleet is configured");
    assert_eq!(synced.robot_id, "ward3-a");
    assert_eq!(synced.fleet_url, fleet_url);
    assert_eq!(
        (
            synced.backlog_records,
            synced.backlog_telemetry,
            synced.backlog_maps
        ),
        (0, 0, 0),
        "{synced:?}"
    );
    assert!(!synced.last_success_at.is_empty(), "{synced:?}");
    assert!(synced.last_error.is_empty(), "{synced:?}");
    assert!(synced.batches_sent > 0, "{synced:?}");
    let refused = grpc_state(&rt, &distrusting)
        .fleet_sync
        .expect("a fleet is configured");
    assert!(refused.last_error.contains("not trusted"), "{refused:?}");
    assert!(refused.backlog_records > 0, "{refused:?}");
    assert!(refused.last_success_at.is_empty(), "{refused:?}");
}

#[test]
fn a_robot_with_nothing_new_to_send_still_tells_the_fleet_it_is_there_and_its_phase() {
    let pg = PgServer::start();
    let database_url = pg.create_database("fleet");
    let logs = TempDir::new("fleet-logs");
    let fleet = FleetServer::start(&database_url, "127.0.0.1:0", logs.path());
    let reviewer = fleet_token(&database_url, "reviewer", "ward review", None);
    let token = fleet_token(&database_url, "robot", "ward3-a", Some("ward3-a"));
    let robot = Robot::start("ward3-a", &format!("http://{}", fleet.addr()), &token);
    robot.wait_synced();
    let row = |fleet: &FleetServer| -> Value {
        fleet.get("/api/v1/fleet/overview", &reviewer)["robots"]
            .as_array()
            .expect("robots")
            .iter()
            .find(|r| r["robot_id"] == "ward3-a")
            .cloned()
            .expect("the robot's row")
    };
    // Nothing new happens on the robot; its contact on the fleet page still moves on, so a
    // reviewer never reads a robot that is there as silent.
    let next_contact = |after: &Value| {
        wait_for("a status-only contact", || {
            let now = row(&fleet);
            (now["last_contact_at"] != after["last_contact_at"]).then_some(now)
        })
    };
    let first = next_contact(&row(&fleet));
    assert_eq!(first["phase"], "idle", "{first}");
    let batches = robot.sync()["batches_sent"].clone();
    let later = next_contact(&first);
    assert_eq!(later["phase"], "idle", "{later}");
    assert!(
        later["since_contact_s"].as_f64().expect("seconds") * 1000.0
            < (nursebot_server::fleet::sync::STATUS_INTERVAL_MS * 2) as f64,
        "{later}"
    );
    let s = robot.sync();
    assert_eq!(s["batches_sent"], batches, "a status push is no batch: {s}");
    assert_eq!(s["backlog_records"], 0, "{s}");
}
