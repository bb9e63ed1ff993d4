//! The fleet's test helpers, shared by `tests/tests/fleet.rs` and `tests/tests/browser_fleet.rs`:
//! a running `nursebot fleet serve` (started, killed and restarted on its address), fleet tokens
//! made with the CLI, and a simulated robot that syncs to a fleet, with its sync status.

use crate::{TempDir, TestServer, created_token, nursebot_bin, wait_for};
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

/// How long a request to a fleet or a robot may take before the test fails (a busy machine).
const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

/// A running `nursebot fleet serve`, killed when dropped.
pub struct FleetServer {
    child: Option<Child>,
    addr: SocketAddr,
    database_url: String,
    log: PathBuf,
    /// Its flags after the address (TLS), kept for a restart.
    extra: Vec<String>,
}

impl FleetServer {
    /// Starts one on `http` (`127.0.0.1:0` for a free port), logging into a new file in `log_dir`.
    pub fn start(database_url: &str, http: &str, log_dir: &Path) -> Self {
        Self::start_with(database_url, http, log_dir, &[])
    }

    /// Started with `extra` flags too (`--tls-cert …`).
    pub fn start_with(database_url: &str, http: &str, log_dir: &Path, extra: &[String]) -> Self {
        static STARTS: AtomicU32 = AtomicU32::new(0);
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
            .args(["fleet", "serve", "--database-url", database_url])
            .args(["--http", http])
            .args(extra)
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
            extra: extra.to_vec(),
        }
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The URL of `path` on it, `https://` when it was started with a certificate.
    pub fn url(&self, path: &str) -> String {
        let scheme = if self.extra.iter().any(|a| a == "--tls-cert") {
            "https"
        } else {
            "http"
        };
        format!("{scheme}://{}{path}", self.addr)
    }

    /// A review read over plain HTTP that must answer 200 the first time (a restart of
    /// PostgreSQL must not show to a reviewer); otherwise fails with what the server logged.
    pub fn get(&self, path: &str, token: &str) -> Value {
        let url = self.url(path);
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(REQUEST_TIMEOUT))
            .build()
            .into();
        let (status, text) = match agent
            .get(&url)
            .header("Authorization", format!("Bearer {token}"))
            .call()
        {
            Ok(mut r) => (
                r.status().as_u16(),
                r.body_mut().read_to_string().unwrap_or_default(),
            ),
            Err(e) => (0, e.to_string()),
        };
        assert_eq!(
            status,
            200,
            "GET {url}: {text}\nthe fleet server logged:\n{}",
            self.log()
        );
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("GET {url}: not JSON ({e}): {text}"))
    }

    /// Kills it at once (SIGKILL), as a power cut would.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Starts it again on the same address (robots keep their URL).
    pub fn restart(&mut self, log_dir: &Path) {
        self.kill9();
        let mut again = Self::start_with(
            &self.database_url,
            &self.addr.to_string(),
            log_dir,
            &self.extra,
        );
        self.child = again.child.take();
        self.log = again.log.clone();
    }

    /// What its current run has logged.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for FleetServer {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// `nursebot fleet token create`; the token. A robot's token names its robot.
pub fn fleet_token(database_url: &str, role: &str, name: &str, robot: Option<&str>) -> String {
    let mut args = vec!["fleet", "token", "--database-url", database_url, "create"];
    args.extend(["--role", role, "--name", name]);
    if let Some(r) = robot {
        args.extend(["--robot", r]);
    }
    created_token(&args)
}

/// A simulated robot (`nursebot serve` on a fresh database in `dir`) that syncs to the fleet at
/// `fleet_url` as `id` with the robot token `token`, trusting `fleet_ca` for an `https://` fleet.
/// Also the `serve` flags that point it at the fleet, for a restart.
pub fn start_syncing_robot(
    dir: &TempDir,
    id: &str,
    fleet_url: &str,
    token: &str,
    fleet_ca: Option<&Path>,
) -> (TestServer, Vec<String>) {
    let token_file = dir.path().join("fleet.token");
    std::fs::write(&token_file, token).expect("the token file");
    let mut fleet_args: Vec<String> = vec![
        "--fleet-url".into(),
        fleet_url.into(),
        "--fleet-token-file".into(),
        token_file.to_str().expect("a UTF-8 path").into(),
        "--fleet-robot-id".into(),
        id.into(),
    ];
    if let Some(ca) = fleet_ca {
        fleet_args.push("--fleet-ca".into());
        fleet_args.push(ca.to_str().expect("a UTF-8 path").into());
    }
    let server = TestServer::start_with_args(
        dir.path(),
        &dir.path().join("nursebot.db"),
        &fleet_args.iter().map(Into::into).collect::<Vec<_>>(),
    );
    (server, fleet_args)
}

/// The robot's fleet sync status, as its state shows it to the nurse's tablet.
pub fn sync_status(server: &TestServer, token: &str) -> Value {
    let url = server.url("/api/v1/robot/state");
    let mut r = ureq::get(&url)
        .header("Authorization", format!("Bearer {token}"))
        .call()
        .unwrap_or_else(|e| panic!("GET {url}: {e}"));
    let state: Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap_or_default())
        .expect("the state is JSON");
    assert!(state["fleet_sync"].is_object(), "{state}");
    state["fleet_sync"].clone()
}

/// Waits (up to `timeout`) until the fleet has acknowledged everything the robot holds, with no
/// error since.
pub fn wait_synced(server: &TestServer, token: &str, robot_id: &str, timeout: Duration) {
    wait_for(timeout, &format!("{robot_id} to be in sync"), || {
        let s = sync_status(server, token);
        (s["backlog_records"] == 0
            && s["backlog_telemetry"] == 0
            && s["backlog_maps"] == 0
            && s["last_error"].is_null()
            && s["last_success_at"].is_string())
        .then_some(())
    });
}
