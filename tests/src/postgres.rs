//! A throw-away PostgreSQL server for the fleet tests: Debian's binaries
//! (/usr/lib/postgresql/*/bin, installed by scripts/test) run `initdb` and `pg_ctl` in a fresh
//! temporary directory, listening on 127.0.0.1 on a free port only, and the cluster is stopped and
//! removed when the guard is dropped. `initdb` refuses to run as root, so a test running as root
//! runs them as Debian's `postgres` user (`runuser -u postgres --`), which owns the directory.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The user PostgreSQL runs as when the tests run as root (Debian's package creates it).
const PG_USER_WHEN_ROOT: &str = "postgres";
/// How many free ports to try if another process takes the one picked before PostgreSQL binds it.
const START_ATTEMPTS: usize = 5;

/// A running PostgreSQL cluster of one test.
pub struct PgServer {
    bin: PathBuf,
    dir: crate::TempDir,
    run_as: Option<&'static str>,
    /// The port it listens on (127.0.0.1).
    pub port: u16,
}

/// The newest Debian PostgreSQL bin directory, e.g. /usr/lib/postgresql/15/bin.
fn debian_bin_dir() -> PathBuf {
    let mut dirs: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .expect("PostgreSQL is installed (/usr/lib/postgresql; scripts/test installs `postgresql`)")
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let major = e.file_name().to_str()?.parse().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").is_file().then_some((major, bin))
        })
        .collect();
    dirs.sort();
    dirs.pop()
        .expect("a /usr/lib/postgresql/N/bin with initdb")
        .1
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
        .unwrap_or(false)
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free loopback port")
        .port()
}

impl PgServer {
    /// Creates a cluster in a fresh temporary directory and starts it on a free loopback port.
    pub fn start() -> Self {
        let bin = debian_bin_dir();
        let dir = crate::TempDir::new("postgres");
        let run_as = is_root().then_some(PG_USER_WHEN_ROOT);
        if let Some(user) = run_as {
            let status = Command::new("chown")
                .args(["-R", user])
                .arg(dir.path())
                .status()
                .expect("chown runs");
            assert!(status.success(), "chown of the cluster directory to {user}");
        }
        let mut pg = Self {
            bin,
            dir,
            run_as,
            port: 0,
        };
        let data = pg.data_dir();
        let out = pg.tool(
            "initdb",
            &[
                "-D".as_ref(),
                data.as_os_str(),
                "-U".as_ref(),
                "postgres".as_ref(),
                "--auth=trust".as_ref(),
                "--no-sync".as_ref(),
                "-E".as_ref(),
                "UTF8".as_ref(),
            ],
        );
        assert!(out.status.success(), "initdb: {}", describe(&out));
        for attempt in 1..=START_ATTEMPTS {
            pg.port = free_port();
            let out = pg.pg_ctl("start");
            if out.status.success() {
                break;
            }
            assert!(
                attempt < START_ATTEMPTS,
                "pg_ctl start: {} log: {}",
                describe(&out),
                pg.log()
            );
        }
        pg
    }

    fn data_dir(&self) -> PathBuf {
        self.dir.path().join("data")
    }

    /// What the server logged.
    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("postgres.log")).unwrap_or_default()
    }

    fn tool(&self, name: &str, args: &[&std::ffi::OsStr]) -> Output {
        let exe = self.bin.join(name);
        let mut command = match self.run_as {
            Some(user) => {
                let mut c = Command::new("runuser");
                c.args(["-u", user, "--"]).arg(exe);
                c
            }
            None => Command::new(exe),
        };
        // A directory the PostgreSQL user may enter, whatever the test's working directory.
        command
            .current_dir(self.dir.path())
            .args(args)
            .output()
            .unwrap_or_else(|e| panic!("{name} runs: {e}"))
    }

    fn pg_ctl(&self, action: &str) -> Output {
        let options = format!(
            "-c listen_addresses=127.0.0.1 -p {} -c unix_socket_directories={} -c fsync=off \
             -c max_connections=200",
            self.port,
            self.dir.path().display()
        );
        let data = self.data_dir();
        let log = self.dir.path().join("postgres.log");
        let os = std::ffi::OsStr::new;
        let mut args: Vec<&std::ffi::OsStr> =
            vec![os(action), os("-D"), data.as_os_str(), os("-w")];
        if action != "stop" {
            args.extend([os("-o"), os(&options), os("-l"), log.as_os_str()]);
        }
        args.extend([os("-m"), os("fast")]);
        self.tool("pg_ctl", &args)
    }

    /// Stops the server (fast shutdown: sessions are cut) and starts it again on the same port
    /// and data, for the fault tests; returns when it accepts connections again.
    pub fn restart(&self) {
        let out = self.pg_ctl("restart");
        assert!(
            out.status.success(),
            "pg_ctl restart: {} log: {}",
            describe(&out),
            self.log()
        );
    }

    /// Stops the server (fast shutdown), leaving its data and port for [`Self::start_again`].
    pub fn stop(&self) {
        let out = self.pg_ctl("stop");
        assert!(
            out.status.success(),
            "pg_ctl stop: {} log: {}",
            describe(&out),
            self.log()
        );
    }

    /// Starts a stopped server again on the same port and data; returns when it accepts
    /// connections.
    pub fn start_again(&self) {
        let out = self.pg_ctl("start");
        assert!(
            out.status.success(),
            "pg_ctl start: {} log: {}",
            describe(&out),
            self.log()
        );
    }

    /// Creates a database and returns its URL
    /// (`postgres://postgres@127.0.0.1:PORT/NAME`).
    pub fn create_database(&self, name: &str) -> String {
        let port = self.port.to_string();
        let out = self.tool(
            "createdb",
            &[
                "-h".as_ref(),
                "127.0.0.1".as_ref(),
                "-p".as_ref(),
                port.as_ref(),
                "-U".as_ref(),
                "postgres".as_ref(),
                name.as_ref(),
            ],
        );
        assert!(out.status.success(), "createdb {name}: {}", describe(&out));
        self.url(name)
    }

    /// The URL of a database of this server.
    pub fn url(&self, name: &str) -> String {
        format!("postgres://postgres@127.0.0.1:{}/{name}", self.port)
    }

    /// The cluster's directory.
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }
}

fn describe(out: &Output) -> String {
    format!(
        "{} {} {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

impl Drop for PgServer {
    fn drop(&mut self) {
        // Stop before the directory goes; the temporary directory's own drop removes it.
        let _ = self.pg_ctl("stop");
    }
}
