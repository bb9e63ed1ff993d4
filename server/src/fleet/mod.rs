//! The fleet (issue 16): every robot's records in one PostgreSQL, reviewed across robots and
//! wards, with robots that keep working offline.
//!
//! - [`wire`]: the push protocol (batches, positions) shared by both sides.
//! - [`store`]: the PostgreSQL store (migrations-fleet/), its tokens, the idempotent in-order
//!   ingest and the review queries.
//! - [`server`]: `nursebot fleet serve`, the stateless HTTP API over the store.
//! - [`web`]: the web app's staff screens on the fleet (the page, `GET /api/v1/me`, the fleet
//!   page's overview).
//! - [`sync`]: the robot's sync task (`nursebot serve --fleet-url …`).
//!
//! On the robot nothing changes for safety: SQLite stays the source of truth, and the control
//! loop, the safety log and every command path are independent of the sync task and the network.

pub mod server;
pub mod store;
pub mod sync;
pub mod web;
pub mod wire;

use anyhow::Context;
use clap::{Args, Subcommand};
use std::net::SocketAddr;
use std::process::ExitCode;

/// `nursebot fleet …`.
#[derive(Debug, Args)]
pub struct FleetArgs {
    #[command(subcommand)]
    command: FleetCommand,
}

#[derive(Debug, Subcommand)]
enum FleetCommand {
    /// The fleet server: robots push their records to it, staff review them across robots.
    ///
    /// Migrates the database on start (several servers may share one database and start at
    /// once), serves HTTPS with --tls-cert/--tls-key (plain HTTP only on loopback unless
    /// --insecure-http), prints `nursebot fleet listening: http=ADDR` when bound, and stops on
    /// SIGTERM or Ctrl-C. It keeps no state of its own, so several can run behind a load balancer.
    Serve(ServeFleetArgs),
    /// Fleet tokens: `create --role robot --robot ID`, `create --role reviewer`, `list`, `revoke`.
    Token(FleetTokenArgs),
}

#[derive(Debug, Args)]
struct DatabaseArg {
    /// The fleet's PostgreSQL, e.g. postgres://fleet@db.hospital/fleet.
    #[arg(long, value_name = "URL")]
    database_url: String,
}

#[derive(Debug, Args)]
struct ServeFleetArgs {
    #[command(flatten)]
    database: DatabaseArg,
    /// Address of the HTTP API [default: 127.0.0.1:8090].
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8090")]
    http: SocketAddr,
    /// PEM certificate (chain) to serve HTTPS with (`nursebot cert self-signed` makes a pair);
    /// needs --tls-key. Robots trust it with `--fleet-ca`.
    #[arg(long, value_name = "FILE")]
    tls_cert: Option<std::path::PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, value_name = "FILE")]
    tls_key: Option<std::path::PathBuf>,
    /// Serve plain HTTP on a non-loopback address (refused without it): only behind something
    /// that encrypts the traffic, e.g. the load balancer terminating TLS.
    #[arg(long)]
    insecure_http: bool,
}

#[derive(Debug, Args)]
struct FleetTokenArgs {
    #[command(flatten)]
    database: DatabaseArg,
    #[command(subcommand)]
    action: FleetTokenAction,
}

#[derive(Debug, Subcommand)]
enum FleetTokenAction {
    /// Creates a token and prints it on the last line (the only time it is shown).
    Create {
        /// robot, reviewer or admin.
        #[arg(long)]
        role: String,
        /// Who (or which robot) holds it.
        #[arg(long)]
        name: String,
        /// The robot a robot token pushes for (registered on the fleet by this).
        #[arg(long, value_name = "ID")]
        robot: Option<String>,
    },
    /// Lists tokens (never the tokens themselves).
    List,
    /// Revokes a token by id (from `list`): its robot's pushes are refused from then on.
    Revoke {
        /// The id.
        id: i64,
    },
}

/// Runs `nursebot fleet …`.
pub fn run(args: FleetArgs) -> anyhow::Result<ExitCode> {
    let runtime = crate::cli::runtime()?;
    match args.command {
        FleetCommand::Serve(a) => runtime.block_on(serve(a)),
        FleetCommand::Token(a) => runtime.block_on(token(a)),
    }
}

/// The store, waiting up to `wait` for a PostgreSQL that cannot be reached yet.
async fn connect(url: &str, wait: std::time::Duration) -> anyhow::Result<store::FleetStore> {
    store::FleetStore::connect_within(url, wait)
        .await
        .context("connecting to the fleet database (--database-url)")
}

/// The TLS the fleet serves with, from `--tls-cert` and `--tls-key` (both or neither), and the
/// robot server's rule: plain HTTP only on loopback unless `--insecure-http`.
fn serve_tls(args: &ServeFleetArgs) -> anyhow::Result<Option<crate::tls::ServerTls>> {
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => Some(
            crate::tls::ServerTls::load(&crate::tls::TlsFiles {
                cert: cert.clone(),
                key: key.clone(),
                grpc_client_ca: None,
            })
            .context("the fleet's TLS (--tls-cert, --tls-key)")?,
        ),
        (Some(_), None) => anyhow::bail!("--tls-cert is given but --tls-key is not: give both"),
        (None, Some(_)) => anyhow::bail!("--tls-key is given but --tls-cert is not: give both"),
        (None, None) => None,
    };
    if tls.is_none() && !args.http.ip().is_loopback() && !args.insecure_http {
        anyhow::bail!(
            "--http {}: plain HTTP on a network address is refused, since robot tokens and patient \
             records would cross the network in clear. Give --tls-cert and --tls-key (a first \
             install can make a pair with `nursebot cert self-signed`), or pass --insecure-http \
             if a TLS-terminating load balancer is in front, or listen on 127.0.0.1",
            args.http
        );
    }
    Ok(tls)
}

async fn serve(args: ServeFleetArgs) -> anyhow::Result<ExitCode> {
    use std::io::Write;
    let tls = serve_tls(&args)?;
    crate::cli::install_log_subscriber();
    // A server started together with its database waits for it (logging each try).
    let store = connect(
        &args.database.database_url,
        std::time::Duration::from_secs(store::CONNECT_WAIT_S),
    )
    .await?;
    let listener = tokio::net::TcpListener::bind(args.http)
        .await
        .with_context(|| format!("binding --http {}", args.http))?;
    let addr = listener.local_addr().context("the bound address")?;
    // Before saying it is up: a SIGTERM from then on is a clean stop.
    let stopped = crate::app::shutdown_signal();
    {
        let mut out = std::io::stdout().lock();
        match tls {
            Some(_) => writeln!(out, "TLS on: HTTPS only")?,
            None => writeln!(out, "TLS off: plain HTTP")?,
        }
        writeln!(out, "nursebot fleet listening: http={addr}")?;
        out.flush()?;
    }
    let app = server::router(server::FleetState {
        store: store.clone(),
    });
    match tls {
        Some(tls) => axum::serve(
            crate::tls::TlsListener::new(listener, tls.rest).context("the TLS listener")?,
            app,
        )
        .with_graceful_shutdown(stopped)
        .await
        .context("the fleet HTTPS server")?,
        None => axum::serve(listener, app)
            .with_graceful_shutdown(stopped)
            .await
            .context("the fleet HTTP server")?,
    }
    store.close().await;
    Ok(ExitCode::SUCCESS)
}

async fn token(args: FleetTokenArgs) -> anyhow::Result<ExitCode> {
    // Someone at a terminal: one try, and the error at once.
    let store = connect(&args.database.database_url, std::time::Duration::ZERO).await?;
    match args.action {
        FleetTokenAction::Create { role, name, robot } => {
            let parsed = store::FleetRole::parse(&role).ok_or_else(|| {
                anyhow::anyhow!(
                    "--role `{role}` is not a fleet role; expected robot, reviewer or admin"
                )
            })?;
            if name.trim().is_empty() {
                anyhow::bail!("--name must not be empty");
            }
            let token = store
                .create_token(name.trim(), parsed, robot.as_deref())
                .await?;
            println!(
                "created a fleet {} token for {}; it is shown only now:",
                parsed.name(),
                name.trim()
            );
            println!("{token}");
        }
        FleetTokenAction::List => {
            for t in store.list_tokens().await? {
                println!(
                    "{}\t{}\t{}\t{}{}",
                    t.id,
                    t.role,
                    t.name,
                    t.robot_id.unwrap_or_default(),
                    if t.revoked { "\trevoked" } else { "" }
                );
            }
        }
        FleetTokenAction::Revoke { id } => {
            store.revoke_token(id).await?;
            println!("revoked fleet token {id}");
        }
    }
    store.close().await;
    Ok(ExitCode::SUCCESS)
}
