//! The command line: `nursebot pose`, `nursebot fk`, `nursebot workspace` and `nursebot simulate`;
//! `serve`, `token` and `prune` (retention) for the server.
//!
//! `pose` and `fk` read JSON lines on stdin and answer each with one JSON line on stdout (see
//! [`jsonl`]); `workspace` prints a table or, with `--json`, one JSON report. Parameter files are
//! read once, here, into validated types; without a flag the shipped defaults are used.

mod deploy;
mod fk;
mod jsonl;
mod pose;
pub mod serve_file;
mod simulate;

pub use simulate::{CSV_HEADER, csv_row};
pub(crate) mod workspace;

/// Entry points for the fuzz targets and their regression tests (`fuzz/`): the JSON-lines tools
/// exactly as `nursebot pose` and `nursebot fk` run them, on bytes instead of stdin.
#[doc(hidden)]
pub mod fuzzing {
    use robot_core::Mechanism;
    use serde_json::Value;

    /// Which JSON-lines tool answers.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Tool {
        /// `nursebot pose`.
        Pose,
        /// `nursebot fk`.
        Fk,
    }

    /// Answers `input` as `tool` would; returns the output and how many lines failed.
    pub fn answer_lines(
        tool: Tool,
        mechanism: &Mechanism,
        input: &[u8],
    ) -> anyhow::Result<(Vec<u8>, usize)> {
        let answer: fn(&Mechanism, &str) -> Result<Value, String> = match tool {
            Tool::Pose => super::pose::answer,
            Tool::Fk => super::fk::answer,
        };
        let mut out = Vec::new();
        let failed = super::jsonl::answer_stream(input, &mut out, |line| answer(mechanism, line))?;
        Ok((out, failed))
    }
}

use anyhow::Context;
use clap::{Parser, Subcommand};
use robot_core::{Mechanism, MechanismParams, RobotParams};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Exit status when some input lines were answered with an error.
pub const EXIT_LINE_FAILED: u8 = 1;
/// Exit status for a bad argument or a bad parameter file.
pub const EXIT_USAGE: u8 = 2;

/// nursebot: the on-board server and tools of a patient-transfer nursing robot.
#[derive(Debug, Parser)]
#[command(name = "nursebot", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Inverse kinematics, joint angles, condition number, limit check and holding forces.
    ///
    /// Reads JSON lines on stdin, one pose per line:
    /// {"x_m":0.05,"z_m":0.48,"pitch_deg":5,"yaw_deg":0,"payload_kg":80}
    /// (yaw_deg and payload_kg default to 0) and writes one JSON line per input line:
    /// {"rod_lengths_m":[L1,L2,L3,L4],"u_joint_deg":[U1,U2,U3,U4],"s_joint_deg":[S1,S2,S3,S4],
    /// "condition_number":K,"within_limits":true|false,"violations":[…],
    /// "rod_forces_n":[F1,F2,F3,F4]} (four numbers each, one per leg). Legs are in the order 1–4;
    /// forces are quasi-static and positive when the rod pushes. A bad line is answered in place
    /// with {"line":N,"error":"…"}; the exit status is 1 if any line failed.
    Pose(MechanismArg),
    /// Forward kinematics: the pose that gives four rod lengths.
    ///
    /// Reads JSON lines: {"rod_lengths_m":[0.48,0.52,0.48,0.52],"guess":{"x_m":0,"z_m":0.46,"pitch_deg":0}}
    /// (guess optional: the home pose) and writes {"x_m","y_m","z_m","pitch_deg","yaw_deg",
    /// "iterations","residual_m"}, or {"line":N,"error":"…"} when the input is bad or Newton's
    /// method does not converge to 1e-9 m. The exit status is 1 if any line failed.
    Fk(MechanismArg),
    /// Workspace analysis: sagittal regions over the comfort band, the position workspace with
    /// its volume and largest inscribed cylinder, and whether spreader + slide + lift cover the
    /// paper's 640 mm × 280 mm minimum trajectory range at every body angle of the band.
    Workspace(WorkspaceArgs),
    /// One whole transfer on the simulated robot in simulated time, with a report.
    ///
    /// Plans the transfer (refusing it with the constraint, the time and the value when it is
    /// infeasible), runs the control loop as fast as it goes, confirms the sling when the robot
    /// asks, injects the faults, and reports the outcome, stage timings, rod extremes, body angle,
    /// back-pressure statistics per stage and, for a fault, when it was detected and how the robot
    /// stopped. Exit status 0 when the simulation ran (completed, held or aborted), 1 when the
    /// transfer was refused, 2 for bad input (naming the flag and its limit).
    Simulate(SimulateCommand),
    /// The on-board server: the robot (simulated by default) with its REST API and web app, its
    /// gRPC API and its SQLite records.
    ///
    /// On a first start with no users it creates an admin token and prints it once. It prints
    /// `nursebot listening: http=ADDR grpc=ADDR` when both listeners are bound (port 0 picks free
    /// ports). SIGTERM or Ctrl-C stops taking commands, brings the robot to a braked hold, flushes
    /// telemetry and closes the database. Logs go to stderr (RUST_LOG sets the level).
    Serve(Box<ServeArgs>),
    /// Bearer tokens: create, list, revoke.
    Token(TokenArgs),
    /// TLS certificates: `cert self-signed` makes a pair for a first install.
    Cert(deploy::CertArgs),
    /// The tamper-evident audit log: `audit verify` checks its hash chain.
    Audit(deploy::AuditArgs),
    /// A consistent copy of the database while the server runs (SQLite `VACUUM INTO`), checked
    /// (integrity, audit chain) before it is put in place. Restoring: docs/DEPLOYMENT.md.
    Backup(deploy::BackupArgs),
    /// Retention now: deletes the raw telemetry and pressure maps of transfers that ended more
    /// than DAYS days ago and gives the space back to the file system (VACUUM).
    ///
    /// Transfers, their stage and pressure summaries, surveys and the event log are kept for
    /// ever; each pruned transfer is noted in the database with when and how much. A running
    /// server prunes by itself (`serve --retain-raw-days`), so this is refused while one runs on
    /// the database.
    Prune(PruneArgs),
    /// The fleet store (PostgreSQL): `fleet serve`, the server robots sync to and staff review
    /// across robots; `fleet token` for its tokens. See docs/FLEET.md.
    Fleet(crate::fleet::FleetArgs),
}

#[derive(Debug, clap::Args)]
struct PruneArgs {
    /// Prune the raw data of transfers that ended more than this many days ago (0–36500; 0:
    /// every finished transfer).
    #[arg(long, value_name = "DAYS")]
    older_than_days: u32,
    /// SQLite database file; it must exist.
    #[arg(long, value_name = "PATH", default_value = "data/nursebot.db")]
    db: PathBuf,
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    /// Serve configuration file (TOML; deploy/serve.toml is an example): every flag below has a
    /// key of the same name (dashes as underscores); a flag given here overrides its key.
    #[arg(long, value_name = "FILE")]
    config_file: Option<PathBuf>,
    /// Print the effective settings (flags over file over defaults) as TOML and exit.
    #[arg(long)]
    print_config: bool,
    // Every setting, `None` where its flag is not given.
    #[command(flatten)]
    flags: serve_file::ServeSettings,
}

impl ServeArgs {
    /// Flags over the configuration file over the defaults.
    fn effective(&self) -> anyhow::Result<serve_file::Effective> {
        let file = match &self.config_file {
            Some(path) => serve_file::read(path)?,
            None => serve_file::ServeSettings::default(),
        };
        self.flags.clone().over(file).effective()
    }
}

#[derive(Debug, clap::Args)]
struct TokenArgs {
    #[command(subcommand)]
    action: TokenAction,
    /// SQLite database file; it must exist (`nursebot serve --db PATH` creates it).
    #[arg(
        long,
        value_name = "PATH",
        default_value = "data/nursebot.db",
        global = true
    )]
    db: PathBuf,
}

#[derive(Debug, Subcommand)]
enum TokenAction {
    /// Creates a token and prints it on the last line (the only time it is shown).
    Create {
        /// nurse, reviewer, engineer or admin.
        #[arg(long)]
        role: String,
        /// Who holds it (shown in the audit log).
        #[arg(long)]
        name: String,
    },
    /// Lists tokens' holders and roles (never the tokens).
    List,
    /// Revokes a token by its holder's id (from `token list`).
    Revoke {
        /// The id.
        id: i64,
    },
}

#[derive(Debug, clap::Args)]
struct SimulateCommand {
    #[command(flatten)]
    simulate: simulate::SimulateArgs,
    #[command(flatten)]
    mechanism: MechanismArg,
    /// Robot parameter file; the shipped defaults (config/robot.toml) without it.
    #[arg(long, value_name = "FILE")]
    robot: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct MechanismArg {
    /// Mechanism parameter file (TOML: [geometry], [limits], [mass]); the shipped defaults
    /// (config/mechanism.toml) without it.
    #[arg(long, value_name = "FILE")]
    mechanism: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct WorkspaceArgs {
    #[command(flatten)]
    mechanism: MechanismArg,
    /// Robot parameter file (slide, lift, comfort band, workspace requirement); the shipped
    /// defaults (config/robot.toml) without it.
    #[arg(long, value_name = "FILE")]
    robot: Option<PathBuf>,
    /// Grid step in millimetres (1–100); the robot file's workspace.default_step_mm without it.
    #[arg(long, value_name = "N")]
    step_mm: Option<f64>,
    /// Print the report as one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

/// Runs a parsed command line; the exit code says whether every input was answered.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Pose(m) => {
            let mechanism = load_mechanism(m.mechanism.as_deref())?;
            jsonl::answer_lines(|line| pose::answer(&mechanism, line))
        }
        Command::Fk(m) => {
            let mechanism = load_mechanism(m.mechanism.as_deref())?;
            jsonl::answer_lines(|line| fk::answer(&mechanism, line))
        }
        Command::Workspace(args) => {
            let mechanism = load_mechanism(args.mechanism.mechanism.as_deref())?;
            let robot = load_robot(args.robot.as_deref())?;
            workspace::run(&mechanism, &robot, args.step_mm, args.json)
        }
        Command::Serve(args) => {
            let settings = args.effective()?;
            if args.print_config {
                print!("{}", settings.to_toml());
                return Ok(ExitCode::SUCCESS);
            }
            let mechanism = load_mechanism(settings.mechanism.as_deref())?;
            let robot = load_robot(settings.robot.as_deref())?;
            runtime()?.block_on(serve(mechanism.params().clone(), robot, settings))
        }
        Command::Token(args) => runtime()?.block_on(token(args)),
        Command::Prune(args) => runtime()?.block_on(prune(args)),
        Command::Fleet(args) => crate::fleet::run(args),
        Command::Cert(args) => deploy::cert(args),
        Command::Audit(args) => runtime()?.block_on(deploy::audit(args)),
        Command::Backup(args) => runtime()?.block_on(deploy::backup(args)),
        Command::Simulate(args) => {
            let mechanism = load_mechanism(args.mechanism.mechanism.as_deref())?;
            let robot = load_robot(args.robot.as_deref())?;
            simulate::run(mechanism.params(), &robot, &args.simulate)
        }
    }
}

fn read(path: &Path, what: &str) -> anyhow::Result<String> {
    std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the {what} file {}", path.display()))
}

fn load_mechanism(path: Option<&Path>) -> anyhow::Result<Mechanism> {
    let params = match path {
        None => MechanismParams::shipped(),
        Some(path) => MechanismParams::from_toml(&read(path, "mechanism")?)
            .with_context(|| format!("mechanism file {}", path.display()))?,
    };
    Ok(Mechanism::new(params))
}

fn load_robot(path: Option<&Path>) -> anyhow::Result<RobotParams> {
    match path {
        None => Ok(RobotParams::shipped()),
        Some(path) => RobotParams::from_toml(&read(path, "robot")?)
            .with_context(|| format!("robot file {}", path.display())),
    }
}

/// The async runtime a command runs on.
pub(crate) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

async fn serve(
    mechanism: MechanismParams,
    robot: RobotParams,
    args: serve_file::Effective,
) -> anyhow::Result<ExitCode> {
    use std::io::Write;
    let hardware = match &args.hardware {
        None => robot_core::hardware::file::HardwareFile::all_simulated(),
        Some(path) => robot_core::hardware::file::HardwareFile::from_toml(&read(path, "hardware")?)
            .with_context(|| format!("hardware file {}", path.display()))?,
    };
    install_log_subscriber();
    let config = crate::app::ServeConfig {
        robot: crate::robot::RobotConfig {
            mechanism,
            robot,
            seed: args.seed,
            hardware,
        },
        http: args.http,
        grpc: args.grpc,
        db: args.db,
        tls: args.tls,
        insecure_http: args.insecure_http,
    };
    let retention = args.retain_raw_days;
    let fleet = match &args.fleet {
        None => None,
        Some(f) => Some(crate::fleet::sync::SyncConfig {
            url: f.url.clone(),
            token: read(&f.token_file, "fleet token")?.trim().to_string(),
            robot_id: f.robot_id.clone(),
            trusted_der: match &f.ca {
                Some(ca) => crate::tls::certificates("fleet_ca (--fleet-ca)", ca)?
                    .into_iter()
                    .map(|c| c.to_vec())
                    .collect(),
                None => Vec::new(),
            },
        }),
    };
    let app = crate::app::Application::build(config)
        .await?
        .with_retention(retention)
        .with_fleet_sync(fleet)
        .with_trusted_proxies(crate::proxy::TrustedProxies::new(args.trusted_proxies));
    // Before the server says it is up: a SIGTERM from then on is a clean stop.
    let stopped = crate::app::shutdown_signal();
    let mut out = std::io::stdout().lock();
    writeln!(out, "database: {}", app.db_path().display())?;
    match &app.first_admin_token {
        Some(token) => writeln!(
            out,
            "first start: an admin token was created; it is shown only now:\nadmin token: {token}"
        )?,
        None => writeln!(out, "{}", no_admin_token_note(app.db_path()))?,
    }
    match app.tls() {
        (true, mtls) => writeln!(
            out,
            "TLS on both ports{}",
            if mtls {
                "; gRPC clients must present a certificate"
            } else {
                ""
            }
        )?,
        (false, _) => writeln!(out, "TLS off: plain HTTP and gRPC")?,
    }
    writeln!(
        out,
        "nursebot listening: http={} grpc={}",
        app.http_addr()?,
        app.grpc_addr()?
    )?;
    out.flush()?;
    drop(out);
    app.run_until(stopped).await?;
    Ok(ExitCode::SUCCESS)
}

/// What `serve` says when the database already has tokens: why no admin token is printed, and
/// the command that makes one.
fn no_admin_token_note(db: &Path) -> String {
    format!(
        "no admin token printed: this database already has tokens (one is printed only on the \
         first start of a database with none); to make another admin token run\n  nursebot token \
         create --role admin --name NAME --db {}",
        db.display()
    )
}

/// Opens the database of a command other than `serve`, refusing a missing one with the absolute
/// path it looked for: only `serve` creates a database.
async fn open_existing_db(path: &Path) -> anyhow::Result<crate::db::Db> {
    let abs = std::path::absolute(path)
        .with_context(|| format!("the database path {}", path.display()))?;
    if !abs.is_file() {
        anyhow::bail!(
            "no database at {} (--db {}): only `nursebot serve` creates one, and on its first \
             start prints an admin token; run `nursebot serve --db PATH` first, or give --db the \
             path a running server uses",
            abs.display(),
            path.display()
        );
    }
    crate::db::Db::open_existing(&abs)
        .await
        .with_context(|| format!("opening the database {}", abs.display()))
}

async fn prune(args: PruneArgs) -> anyhow::Result<ExitCode> {
    use crate::retention::{MAX_RETAIN_RAW_DAYS, Reclaim, Retention};
    if args.older_than_days > MAX_RETAIN_RAW_DAYS {
        anyhow::bail!("--older-than-days must be 0–{MAX_RETAIN_RAW_DAYS}");
    }
    let db = open_existing_db(&args.db).await?;
    let abs = std::path::absolute(&args.db).context("the database path")?;
    // No server may write while the file is rewritten; a running one prunes by itself.
    let _lock = crate::db_lock::DbLock::acquire(&abs).context(
        "a running server prunes its own database (serve --retain-raw-days); stop it to prune now",
    )?;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    let cutoff = Retention::Days(args.older_than_days)
        .cutoff(now)
        .context("a cutoff")?;
    let r = crate::retention::prune(&db, &cutoff, Reclaim::Full)
        .await
        .context("pruning")?;
    db.close().await;
    println!(
        "pruned the raw data of {} transfers that ended before {cutoff}: {} telemetry rows, {} \
         pressure maps; database {:.1} MB -> {:.1} MB{}",
        r.transfers,
        r.telemetry_rows,
        r.pressure_maps,
        r.bytes_before as f64 / 1e6,
        r.bytes_after as f64 / 1e6,
        if r.vacuumed { " (vacuumed)" } else { "" }
    );
    Ok(ExitCode::SUCCESS)
}

async fn token(args: TokenArgs) -> anyhow::Result<ExitCode> {
    let db = open_existing_db(&args.db).await?;
    match args.action {
        TokenAction::Create { role, name } => {
            let role = crate::auth::Role::parse(&role)
                .ok_or_else(|| anyhow::anyhow!("--role `{role}` is not a role; expected one of nurse, reviewer, engineer, admin"))?;
            if name.trim().is_empty() {
                anyhow::bail!("--name must not be empty");
            }
            let token = crate::auth::Auth::new(db.clone())
                .create(name.trim(), role)
                .await?;
            println!(
                "created a {} token for {}; it is shown only now:",
                role.name(),
                name.trim()
            );
            println!("{token}");
        }
        TokenAction::List => {
            for u in db.list_users().await? {
                println!(
                    "{}\t{}\t{}\t{}{}",
                    u.id,
                    u.role,
                    u.name,
                    u.created_at,
                    u.revoked_at
                        .map_or(String::new(), |r| format!("\trevoked {r}"))
                );
            }
        }
        TokenAction::Revoke { id } => {
            if !db.revoke_user(id).await? {
                anyhow::bail!("no active token with id {id} (see `nursebot token list`)");
            }
            println!("revoked token {id}");
        }
    }
    db.close().await;
    Ok(ExitCode::SUCCESS)
}

/// The servers' log subscriber (`nursebot serve`, `nursebot fleet serve`, and the API bench,
/// which must log as the server does): `RUST_LOG`, else `info`, to stderr, coloured only on a
/// terminal. A second call keeps the first subscriber.
pub fn install_log_subscriber() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}
