//! A deployment end to end, against the real `nursebot` binary: `serve --config-file` (a whole
//! deployment in one TOML file, flags overriding it, `--print-config`, bad keys refused by name),
//! the audit hash chain (`audit verify` passes an untouched database and catches a row changed,
//! removed or inserted with SQL behind the server's back), and `backup` while a transfer is being
//! recorded (the copy opens, passes `integrity_check` and `audit verify`, and holds the transfer).

use nursebot_tests::{TestServer, run};
use serde_json::{Value, json};
use std::ffi::OsString;
use std::path::Path;
use std::process::Output;
use std::time::{Duration, Instant};

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn path(p: &Path) -> &str {
    p.to_str().expect("a UTF-8 path")
}

#[test]
fn a_config_file_sets_every_flag_flags_override_it_and_bad_keys_are_named() {
    let dir_guard = nursebot_tests::TempDir::new("serve-toml");
    let dir = dir_guard.path().to_path_buf();
    let (cert, key) = (dir.join("tls/cert.pem"), dir.join("tls/key.pem"));
    let o = run(
        &[
            "cert",
            "self-signed",
            "--out",
            path(&dir.join("tls")),
            "--host",
            "127.0.0.1",
        ],
        "",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    // Relative paths are taken from the file's directory.
    let file = dir.join("serve.toml");
    std::fs::write(
        &file,
        "http = \"127.0.0.1:0\"\ngrpc = \"127.0.0.1:0\"\ndb = \"data/ward.db\"\nseed = 7\n\
         tls_cert = \"tls/cert.pem\"\ntls_key = \"tls/key.pem\"\n",
    )
    .unwrap();
    let o = run(
        &[
            "serve",
            "--config-file",
            path(&file),
            "--seed",
            "9",
            "--print-config",
        ],
        "",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let printed = stdout(&o);
    assert!(printed.contains("seed = 9"), "the flag wins: {printed}");
    assert!(printed.contains("http = \"127.0.0.1:0\""), "{printed}");
    assert!(
        printed.contains(&format!("db = \"{}\"", path(&dir.join("data/ward.db")))),
        "{printed}"
    );
    assert!(
        printed.contains(&format!("tls_cert = \"{}\"", path(&cert))),
        "{printed}"
    );
    assert!(printed.contains("# robot is not set"), "{printed}");
    // The printout is itself a configuration file that gives the same settings.
    let again = dir.join("printed.toml");
    std::fs::write(&again, &printed).unwrap();
    let o = run(
        &["serve", "--config-file", path(&again), "--print-config"],
        "",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stdout(&o), printed);

    // The server runs with the file: the test harness gives its own addresses and database as
    // flags (which win), the TLS pair comes from the file.
    let server = TestServer::start_with_args(
        &dir,
        &dir.join("nursebot.db"),
        &[OsString::from("--config-file"), file.clone().into()],
    );
    let plain: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(10)))
        .build()
        .into();
    assert!(
        plain.get(server.url("/healthz")).call().is_err(),
        "TLS from the file: plain HTTP gets no answer"
    );
    let trusting: ureq::Agent = {
        use ureq::tls::{Certificate, RootCerts, TlsConfig, TlsProvider};
        let pem = std::fs::read(&cert).unwrap();
        let tls = TlsConfig::builder()
            .provider(TlsProvider::Rustls)
            .unversioned_rustls_crypto_provider(nursebot_server::tls::ring_provider())
            .root_certs(RootCerts::new_with_certs(&[
                Certificate::from_pem(&pem).unwrap()
            ]))
            .build();
        ureq::Agent::config_builder()
            .tls_config(tls)
            .timeout_global(Some(Duration::from_secs(10)))
            .build()
            .into()
    };
    let r = trusting
        .get(format!("https://127.0.0.1:{}/healthz", server.http.port()))
        .call()
        .expect("HTTPS with the file's certificate");
    assert_eq!(r.status().as_u16(), 200);
    drop(server);
    assert!(key.is_file());

    for (text, key) in [
        ("htttp = \"127.0.0.1:1\"\n", "htttp"),
        ("grpc = \"somewhere\"\n", "grpc"),
        ("seed = -1\n", "seed"),
        ("insecure_http = \"yes\"\n", "insecure_http"),
        ("tls_cert = \"tls/cert.pem\"\n", "tls_key"),
    ] {
        std::fs::write(&file, text).unwrap();
        let o = run(
            &["serve", "--config-file", path(&file), "--print-config"],
            "",
        );
        assert_eq!(o.status.code(), Some(2), "{text}: {}", stdout(&o));
        assert!(stderr(&o).contains(key), "{text}: {}", stderr(&o));
    }
    let o = run(
        &[
            "serve",
            "--config-file",
            path(&dir.join("nope.toml")),
            "--print-config",
        ],
        "",
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("nope.toml"), "{}", stderr(&o));
}

/// A REST client for the few calls these tests make.
struct Rest {
    agent: ureq::Agent,
    base: String,
}

impl Rest {
    fn new(server: &TestServer) -> Self {
        Self {
            agent: ureq::Agent::config_builder()
                .http_status_as_error(false)
                .timeout_global(Some(Duration::from_secs(20)))
                .build()
                .into(),
            base: server.url(""),
        }
    }

    fn call(&self, method: &str, p: &str, token: &str, body: Option<Value>) -> (u16, Value) {
        let b = ureq::http::Request::builder()
            .method(method)
            .uri(format!("{}{p}", self.base))
            .header("Authorization", format!("Bearer {token}"))
            .header("Content-Type", "application/json");
        let r = match body {
            Some(v) => self.agent.run(b.body(v.to_string()).unwrap()),
            None => self.agent.run(b.body(()).unwrap()),
        };
        let mut r = r.unwrap_or_else(|e| panic!("{method} {p}: {e}"));
        let status = r.status().as_u16();
        let text = r.body_mut().read_to_string().unwrap_or_default();
        (status, serde_json::from_str(&text).unwrap_or(Value::Null))
    }

    fn phase(&self, token: &str) -> String {
        let (_, s) = self.call("GET", "/api/v1/robot/state", token, None);
        s["phase"].as_str().unwrap_or_default().to_string()
    }
}

fn wait_for(timeout: Duration, what: &str, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Takes the lease, starts a transfer and returns (lease id, transfer id) once it is moving.
fn start_transfer(rest: &Rest, nurse: &str) -> (String, i64) {
    let (s, p) = rest.call(
        "POST",
        "/api/v1/patients",
        nurse,
        Some(json!({"ward_code": "W3-12", "height_mm": 1650, "weight_kg": 62})),
    );
    assert_eq!(s, 201, "{p}");
    let (s, lease) = rest.call(
        "POST",
        "/api/v1/robot/lease",
        nurse,
        Some(json!({"holder": "nurse A"})),
    );
    assert_eq!(s, 200, "{lease}");
    let lease = lease["lease_id"].as_str().unwrap().to_string();
    let (s, started) = rest.call(
        "POST",
        "/api/v1/robot/transfers",
        nurse,
        Some(json!({"lease_id": lease, "patient_id": p["id"],
                    "from": {"kind": "bed"}, "to": {"kind": "wheelchair", "seat_height_mm": 480}})),
    );
    assert_eq!(s, 201, "{started}");
    (lease, started["transfer_id"].as_i64().unwrap())
}

fn verify(db: &Path) -> Output {
    run(&["audit", "verify", "--db", path(db)], "")
}

/// Runs SQL on a database file directly, as someone with the file would.
fn tamper(db: &Path, sql: &str) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        use sqlx::{ConnectOptions, Connection};
        let mut c = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(db)
            .connect()
            .await
            .expect("the database opens");
        sqlx::raw_sql(sqlx::AssertSqlSafe(sql.to_string()))
            .execute(&mut c)
            .await
            .expect("the edit runs");
        c.close().await.expect("the database closes");
    });
}

#[test]
fn the_audit_chain_verifies_untouched_and_catches_rows_edited_with_sql() {
    let mut server = TestServer::start();
    let rest = Rest::new(&server);
    let nurse = server.token("nurse", "Nurse A");
    let (lease, _) = start_transfer(&rest, &nurse);
    let (s, r) = rest.call(
        "POST",
        "/api/v1/robot/emergency-stop",
        &nurse,
        Some(json!({"reason": "test"})),
    );
    assert_eq!(s, 200, "{r}");
    let (s, r) = rest.call(
        "POST",
        "/api/v1/robot/abort",
        &nurse,
        Some(json!({"lease_id": lease})),
    );
    assert!(s == 200 || s == 409, "{r}");
    // Verified while the server is running, and again after it stopped.
    let o = verify(&server.db);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    assert!(server.terminate());
    let o = verify(&server.db);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    let clean = stdout(&o);
    assert!(clean.starts_with("audit chain verified: "), "{clean}");
    let entries: i64 = clean
        .split_whitespace()
        .nth(3)
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("a record count in {clean:?}"));
    assert!(
        entries >= 4,
        "lease, phases and the stop are chained: {clean}"
    );

    let cases = [
        (
            "UPDATE events SET detail = '{\"reason\":\"nothing happened\"}' WHERE id = 3",
            "record changed: events row 3",
        ),
        (
            "DELETE FROM events WHERE id = 2",
            "record removed: events row 2",
        ),
        (
            "INSERT INTO events (kind, name, detail, created_at) VALUES ('command', 'resume', '{}', '2026-01-01T00:00:00.000Z')",
            "record inserted outside the chain: events row",
        ),
        (
            "DELETE FROM audit_chain WHERE seq = 2; DELETE FROM events WHERE id = 2",
            "chain broken at entry 3",
        ),
        (
            "UPDATE audit_chain SET record_id = 99 WHERE seq = 1",
            "chain entry 1 was edited",
        ),
    ];
    for (n, (sql, expected)) in cases.iter().enumerate() {
        let copy = server.dir.join(format!("tampered-{n}.db"));
        std::fs::copy(&server.db, &copy).unwrap();
        tamper(&copy, sql);
        let o = verify(&copy);
        assert_eq!(o.status.code(), Some(1), "{sql}: {}", stdout(&o));
        assert!(
            stdout(&o).contains(expected),
            "{sql}: expected {expected:?} in {}",
            stdout(&o)
        );
    }
    let o = verify(&server.dir.join("missing.db"));
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--db"), "{}", stderr(&o));
}

#[test]
fn a_backup_taken_during_a_transfer_opens_and_verifies() {
    let server = TestServer::start();
    let rest = Rest::new(&server);
    let nurse = server.token("nurse", "Nurse A");
    let (lease, transfer) = start_transfer(&rest, &nurse);
    // Heartbeats keep the lease while the copy is made.
    let beat = {
        let base = rest.base.clone();
        let nurse = nurse.clone();
        let lease = lease.clone();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let s = stop.clone();
        let t = std::thread::spawn(move || {
            let agent: ureq::Agent = ureq::Agent::config_builder()
                .http_status_as_error(false)
                .build()
                .into();
            while !s.load(std::sync::atomic::Ordering::Relaxed) {
                let _ = agent
                    .post(format!("{base}/api/v1/robot/heartbeat"))
                    .header("Authorization", format!("Bearer {nurse}"))
                    .send_json(json!({ "lease_id": lease }));
                std::thread::sleep(Duration::from_millis(150));
            }
        });
        (stop, t)
    };
    wait_for(Duration::from_secs(10), "approach", || {
        rest.phase(&nurse) == "approach"
    });
    let to = server.dir.join("backups/nursebot-copy.db");
    std::fs::create_dir_all(to.parent().unwrap()).unwrap();
    let o = run(&["backup", "--db", path(&server.db), "--to", path(&to)], "");
    beat.0.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = beat.1.join();
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    assert!(stdout(&o).contains("integrity ok"), "{}", stdout(&o));
    assert!(
        stdout(&o).contains("audit chain verified"),
        "{}",
        stdout(&o)
    );

    let o = verify(&to);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    let (integrity, outcome, users) = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(async {
            use sqlx::ConnectOptions;
            let mut c = sqlx::sqlite::SqliteConnectOptions::new()
                .filename(&to)
                .connect()
                .await
                .expect("the copy opens");
            let integrity: String = sqlx::query_scalar("PRAGMA integrity_check")
                .fetch_one(&mut c)
                .await
                .unwrap();
            let outcome: String = sqlx::query_scalar("SELECT outcome FROM transfers WHERE id = ?")
                .bind(transfer)
                .fetch_one(&mut c)
                .await
                .unwrap();
            let users: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM users")
                .fetch_one(&mut c)
                .await
                .unwrap();
            (integrity, outcome, users)
        });
    assert_eq!(integrity, "ok");
    // The copy was taken while the transfer was being recorded.
    assert_eq!(outcome, "in_progress");
    assert!(users >= 2, "the users came along");

    // A second backup to the same file is refused, naming the flag.
    let o = run(&["backup", "--db", path(&server.db), "--to", path(&to)], "");
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--to"), "{}", stderr(&o));
}
