//! The fleet store's benchmark (issue 16; figures in docs/FLEET.md and docs/PERFORMANCE.md). It
//! starts its own PostgreSQL (tests/src/postgres.rs) and `nursebot fleet serve`, then measures:
//!
//! 1. sync throughput of telemetry into PostgreSQL: robots' batches pushed over HTTP to the fleet
//!    server (JSON, the real ingest path), the same batches through the store directly, and a
//!    plain `COPY` of the same rows into an identical table, in the same run;
//! 2. review queries on a generated fleet (100 robots, 1 000 000 transfers by default): a
//!    filtered history page (p50, p99 over many pages) and the comfort report.
//!
//! `cargo run --release -p nursebot-tests --bin nursebot-fleet-bench -- [ROWS] [TRANSFERS]`.

use nursebot_server::db::TransferFilter;
use nursebot_server::fleet::store::{FleetRole, FleetStore};
use nursebot_server::fleet::wire::{self, Batch, Positions, TelemetryColumns};
use nursebot_tests::postgres::PgServer;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Instant;

/// Telemetry rows pushed in the throughput runs, by default.
const DEFAULT_ROWS: usize = 200_000;
/// Transfers in the generated fleet, by default (the size).
const DEFAULT_TRANSFERS: i64 = 1_000_000;
/// Robots in the generated fleet (the size).
const ROBOTS: i64 = 100;
/// History pages timed.
const PAGES: usize = 200;
/// Comfort reports timed.
const REPORTS: usize = 20;

fn columns(transfer: i64, first_tick: i64, n: usize) -> TelemetryColumns {
    let mut t = TelemetryColumns {
        values: vec![Vec::with_capacity(n); wire::TELEMETRY_VALUE_COLUMNS.len()],
        ..TelemetryColumns::default()
    };
    for i in 0..n {
        let tick = first_tick + i as i64 * 20;
        t.transfer_id.push(transfer);
        t.tick.push(tick);
        t.robot_time_s.push(tick as f64 / 1000.0);
        t.phase.push("lifting".into());
        t.stage.push(Some("lift".into()));
        for (c, col) in t.values.iter_mut().enumerate() {
            col.push(Some(0.4 + c as f64 * 0.01 + i as f64 * 1e-6));
        }
    }
    t
}

fn batches(robot: &str, rows: usize) -> Vec<Batch> {
    let mut out = Vec::new();
    let mut after = Positions::default();
    let mut done = 0;
    while done < rows {
        let n = (rows - done).min(wire::MAX_BATCH_TELEMETRY);
        let transfer = 1 + (done / 50_000) as i64;
        let t = columns(transfer, (done % 50_000) as i64 * 20, n);
        let last = (t.transfer_id[n - 1], t.tick[n - 1]);
        out.push(Batch {
            robot_id: robot.into(),
            after,
            records: vec![],
            telemetry: t,
            maps: vec![],
            status: serde_json::Value::Null,
        });
        after.telemetry = last;
        done += n;
    }
    out
}

fn percentile(sorted_ms: &[f64], p: f64) -> f64 {
    let i = ((sorted_ms.len() as f64 - 1.0) * p).round() as usize;
    sorted_ms[i]
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let rows: usize = args.next().map_or(Ok(DEFAULT_ROWS), |a| a.parse())?;
    let transfers: i64 = args.next().map_or(Ok(DEFAULT_TRANSFERS), |a| a.parse())?;
    let pg = PgServer::start();
    let url = pg.create_database("bench");
    let store = FleetStore::connect(&url).await?;
    let pool = store.pool().clone();

    // 1a. Over HTTP through `nursebot fleet serve`.
    let token = store
        .create_token("bench-http", FleetRole::Robot, Some("bench-http"))
        .await?;
    let mut child = Command::new(nursebot_tests::nursebot_bin())
        .args([
            "fleet",
            "serve",
            "--database-url",
            &url,
            "--http",
            "127.0.0.1:0",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()?;
    let mut lines = BufReader::new(child.stdout.take().expect("stdout")).lines();
    let addr = loop {
        let line = lines.next().expect("the fleet server listens")?;
        if let Some(a) = line.strip_prefix("nursebot fleet listening: http=") {
            break a.trim().to_string();
        }
    };
    let http_batches: Vec<Vec<u8>> = batches("bench-http", rows)
        .iter()
        .map(serde_json::to_vec)
        .collect::<Result<_, _>>()?;
    let push_url = format!("http://{addr}{}", wire::PUSH_PATH);
    let http_s = tokio::task::spawn_blocking(move || -> anyhow::Result<f64> {
        let agent = ureq::Agent::new_with_defaults();
        let started = Instant::now();
        for body in &http_batches {
            agent
                .post(&push_url)
                .header("Authorization", &format!("Bearer {token}"))
                .header("Content-Type", "application/json")
                .send(&body[..])?;
        }
        Ok(started.elapsed().as_secs_f64())
    })
    .await??;
    let _ = child.kill();
    let _ = child.wait();

    // 1b. The same batches through the store (no HTTP, no JSON): `COPY` inside the ingest
    // transaction.
    store
        .create_token("bench-store", FleetRole::Robot, Some("bench-store"))
        .await?;
    let direct = batches("bench-store", rows);
    let started = Instant::now();
    for b in &direct {
        store.ingest(b).await?;
    }
    let store_s = started.elapsed().as_secs_f64();

    // 1c. A plain COPY of the same rows into an identical table.
    sqlx::query("CREATE TABLE telemetry_copy (LIKE telemetry INCLUDING ALL)")
        .execute(&pool)
        .await?;
    let mut text = String::new();
    for b in &direct {
        let t = &b.telemetry;
        for i in 0..t.len() {
            use std::fmt::Write;
            let _ = write!(
                text,
                "bench-copy\t{}\t{}\t{}\t{}\t{}",
                t.transfer_id[i],
                t.tick[i],
                t.robot_time_s[i],
                t.phase[i],
                t.stage[i].as_deref().unwrap_or("\\N")
            );
            for c in &t.values {
                let _ = write!(text, "\t{}", c[i].map_or("\\N".into(), |v| v.to_string()));
            }
            text.push('\n');
        }
    }
    let started = Instant::now();
    let mut conn = pool.acquire().await?;
    let mut copy = conn
        .copy_in_raw(&format!(
            "COPY telemetry_copy (robot_id, transfer_id, tick, robot_time_s, phase, stage, {}) FROM STDIN",
            wire::TELEMETRY_VALUE_COLUMNS.join(", ")
        ))
        .await?;
    copy.send(text.as_bytes()).await?;
    copy.finish().await?;
    drop(conn);
    let copy_s = started.elapsed().as_secs_f64();
    let rate = |s: f64| rows as f64 / s;
    println!("telemetry rows: {rows}");
    println!(
        "push over HTTP (JSON, fleet serve): {:.0} rows/s ({:.2} of COPY)",
        rate(http_s),
        copy_s / http_s
    );
    println!(
        "store ingest (COPY in the ingest transaction): {:.0} rows/s ({:.2} of COPY)",
        rate(store_s),
        copy_s / store_s
    );
    println!("plain COPY: {:.0} rows/s", rate(copy_s));

    // 2. A generated fleet: ROBOTS robots, `transfers` transfers over a year, a survey on a
    // third of them.
    let started = Instant::now();
    sqlx::query(
        "INSERT INTO transfers (robot_id, local_id, patient_id, from_kind, from_seat_mm, to_kind, \
         to_seat_mm, distance_m, planned_duration_s, outcome, started_by, started_at, ended_at) \
         SELECT 'robot-' || (g % $2), g / $2 + 1, g % 500, 'chair', 450, 'bed', 550, 1.5, 40, \
         (ARRAY['completed','completed','completed','aborted','held'])[1 + g % 5], 1, \
         to_char(timestamp '2026-01-01' + (g * interval '31 seconds'), 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"'), \
         NULL FROM generate_series(0, $1 - 1) g",
    )
    .bind(transfers)
    .bind(ROBOTS)
    .execute(&pool)
    .await?;
    sqlx::query(
        "INSERT INTO surveys (robot_id, transfer_id, nurse_id, starting, lifting, steady, \
         lowering, overall, comment, submitted_at) SELECT robot_id, local_id, 2, \
         (ARRAY['good','comfortable','acceptable','uncomfortable'])[1 + local_id % 4], 'good', \
         'comfortable', 'acceptable', 'good', '', started_at FROM transfers \
         WHERE local_id % 3 = 0 AND robot_id LIKE 'robot-%'",
    )
    .execute(&pool)
    .await?;
    // A fleet in service is vacuumed by autovacuum (so index-only scans can skip the heap);
    // freshly loaded data is not yet.
    sqlx::query("VACUUM ANALYZE").execute(&pool).await?;
    println!(
        "generated {transfers} transfers of {ROBOTS} robots in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let mut page_ms = Vec::with_capacity(PAGES);
    let mut fleet_page_ms = Vec::with_capacity(PAGES / 2);
    let mut robot_page_ms = Vec::with_capacity(PAGES / 2);
    for i in 0..PAGES {
        // A month's window somewhere in the year, completed transfers, the first page or the
        // third, half of them of one robot.
        let day = 1 + (i * 7) % 330;
        let f = TransferFilter {
            patient_id: None,
            since: Some(format!(
                "2026-{:02}-{:02}T00:00:00.000Z",
                1 + day / 31 % 12,
                1 + day % 28
            )),
            until: Some(format!(
                "2026-{:02}-{:02}T00:00:00.000Z",
                1 + (day / 31 + 1) % 12,
                1 + day % 28
            )),
            outcome: Some(nursebot_server::records::Outcome::Completed),
            robot: None,
        };
        let robot = (i % 2 == 0).then(|| format!("robot-{}", i % ROBOTS as usize));
        let started = Instant::now();
        store
            .list_transfers(&f, robot.as_deref(), 50, if i % 3 == 0 { 100 } else { 0 })
            .await?;
        let ms = started.elapsed().as_secs_f64() * 1e3;
        page_ms.push(ms);
        match robot {
            Some(_) => robot_page_ms.push(ms),
            None => fleet_page_ms.push(ms),
        }
    }
    for (what, ms) in [
        ("all", &mut page_ms),
        ("the whole fleet's", &mut fleet_page_ms),
        ("one robot's", &mut robot_page_ms),
    ] {
        ms.sort_by(f64::total_cmp);
        println!(
            "history page (filtered, 50 rows, with total; {what}): p50 {:.1} ms, p99 {:.1} ms",
            percentile(ms, 0.5),
            percentile(ms, 0.99)
        );
    }
    // The comfort report as the fleet serves it (counted in PostgreSQL): over one month of
    // the fleet, and over the whole fleet.
    let mut report_ms = Vec::with_capacity(REPORTS);
    let mut whole_ms = Vec::with_capacity(REPORTS);
    for i in 0..REPORTS {
        let f = TransferFilter {
            since: Some(format!("2026-{:02}-01T00:00:00.000Z", 1 + i % 11)),
            until: Some(format!("2026-{:02}-01T00:00:00.000Z", 2 + i % 11)),
            ..TransferFilter::default()
        };
        let started = Instant::now();
        store.comfort_report(&f, None).await?;
        report_ms.push(started.elapsed().as_secs_f64() * 1e3);
        let started = Instant::now();
        let all = store
            .comfort_report(&TransferFilter::default(), None)
            .await?;
        whole_ms.push(started.elapsed().as_secs_f64() * 1e3);
        assert!(all.surveys > 0, "the generated fleet has surveys");
    }
    report_ms.sort_by(f64::total_cmp);
    whole_ms.sort_by(f64::total_cmp);
    println!(
        "comfort report (one month of the fleet): p50 {:.1} ms, max {:.1} ms",
        percentile(&report_ms, 0.5),
        report_ms[report_ms.len() - 1]
    );
    println!(
        "comfort report (the whole fleet): p50 {:.1} ms, max {:.1} ms",
        percentile(&whole_ms, 0.5),
        whole_ms[whole_ms.len() - 1]
    );
    store.close().await;
    Ok(())
}
