//! A deployment end to end, against the real `nursebot` binary: `serve --config-file` (a whole
//! deployment in one TOML file, flags overriding it, `--print-config`, bad keys refused by name),
//! the audit hash chain (`audit verify` passes an untouched database and catches a row changed,
//! removed or inserted with SQL behind the server's back), and `backup` while a transfer is being
//! recorded (the copy opens, passes `integrity_check` and `audit verify`, and holds the transfer).

use nursebot_tests::rest::{Client, Heartbeat};
use nursebot_tests::{TestServer, run, wait_for};
use serde_json::json;
use std::ffi::OsString;
use std::path::Path;
use std::process::Output;
use std::time::Duration;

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

/// Takes the lease, starts a transfer and returns (lease id, transfer id) once it is moving.
fn start_transfer(rest: &Client, nurse: &str) -> (String, i64) {
    let patient = rest.create_patient(nurse);
    let lease = rest.post("/api/v1/robot/lease", nurse, &json!({"holder": "nurse A"}));
    assert_eq!(lease.status, 200, "{}", lease.text);
    let lease = lease.json()["lease_id"].as_str().unwrap().to_string();
    let started = rest.post(
        "/api/v1/robot/transfers",
        nurse,
        &json!({"lease_id": lease, "patient_id": patient,
                "from": {"kind": "bed"}, "to": {"kind": "wheelchair", "seat_height_mm": 480}}),
    );
    assert_eq!(started.status, 201, "{}", started.text);
    (lease, started.json()["transfer_id"].as_i64().unwrap())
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
    let rest = Client::new(&server);
    let nurse = server.token("nurse", "Nurse A");
    let (lease, _) = start_transfer(&rest, &nurse);
    let r = rest.post(
        "/api/v1/robot/emergency-stop",
        &nurse,
        &json!({"reason": "test"}),
    );
    assert_eq!(r.status, 200, "{}", r.text);
    let r = rest.post("/api/v1/robot/abort", &nurse, &json!({"lease_id": lease}));
    assert!(r.status == 200 || r.status == 409, "{}", r.text);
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
    let rest = Client::new(&server);
    let nurse = server.token("nurse", "Nurse A");
    let (lease, transfer) = start_transfer(&rest, &nurse);
    // Heartbeats keep the lease while the copy is made.
    let beat = Heartbeat::start(&server, &nurse, &lease);
    wait_for(Duration::from_secs(10), "approach", || {
        (rest.phase(&nurse) == "approach").then_some(())
    });
    let to = server.dir.join("backups/nursebot-copy.db");
    std::fs::create_dir_all(to.parent().unwrap()).unwrap();
    let o = run(&["backup", "--db", path(&server.db), "--to", path(&to)], "");
    drop(beat);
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
