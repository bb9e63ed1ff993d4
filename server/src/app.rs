//! `Application::build(config)`: opens the database, starts the robot, binds the REST and gRPC
//! listeners (two ports, so tonic keeps its own HTTP/2 transport settings such as keep-alive) and
//! reports the ports it bound; `run_until_stopped` serves until SIGTERM or Ctrl-C, then brings the
//! robot to a braked hold, flushes the records and closes the database.

use crate::auth::{Auth, Role};
use crate::db::Db;
use crate::db_lock::DbLock;
use crate::robot::{Robot, RobotConfig};
use anyhow::Context;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// What `nursebot serve` needs.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// The robot's parameters and seed.
    pub robot: RobotConfig,
    /// REST and web app address.
    pub http: SocketAddr,
    /// gRPC address.
    pub grpc: SocketAddr,
    /// SQLite file.
    pub db: PathBuf,
    /// TLS certificate, key and optional gRPC client authority; plain HTTP without it.
    pub tls: Option<crate::tls::TlsFiles>,
    /// Serve plain HTTP on a non-loopback address anyway (`--insecure-http`).
    pub insecure_http: bool,
}

/// What the API layers share, behind one `Arc`: the edge and every handler that reads it take
/// a copy per request, and one reference count is cheaper than one per field.
#[derive(Clone)]
pub struct AppState(Arc<Shared>);

impl std::ops::Deref for AppState {
    type Target = Shared;

    fn deref(&self) -> &Shared {
        &self.0
    }
}

/// What [`AppState`] holds.
#[derive(Clone)]
pub struct Shared {
    /// The robot.
    pub robot: Robot,
    /// The records the review routes read and write (the robot's own store).
    pub records: Arc<dyn crate::records::Records>,
    /// Token checks.
    pub auth: Arc<Auth>,
    /// When the server started.
    pub started: Instant,
    /// Request counters for `/metrics`.
    pub metrics: Arc<crate::metrics::Metrics>,
    /// Turns true when the server starts shutting down: long-lived streams end on it, so a
    /// graceful shutdown never waits on a client that keeps one open.
    pub stopping: tokio::sync::watch::Receiver<bool>,
    /// The fleet sync task's status (disabled without a fleet).
    pub fleet_sync: Arc<crate::fleet::sync::SyncStatus>,
    /// Peers whose `X-Forwarded-For` names the client (`with_trusted_proxies`; none by default).
    pub proxies: Arc<crate::proxy::TrustedProxies>,
}

impl AppState {
    /// The client's address for per-client limits and their logs: the peer's, or behind a
    /// trusted proxy the one it forwarded (`crate::proxy`).
    pub fn client_address<'a>(
        &self,
        peer: std::net::IpAddr,
        forwarded_for: impl IntoIterator<Item = Option<&'a str>>,
    ) -> std::net::IpAddr {
        self.proxies.client(peer, forwarded_for)
    }

    /// Resolves once the server is shutting down (or can no longer say).
    pub async fn stopped(&self) {
        let mut stopping = self.stopping.clone();
        let _ = stopping.wait_for(|s| *s).await;
    }
}

/// The layer of each of the two doors, added once on its server: it puts a [`Door`] around
/// the routes beneath. What a door does with a call is its own module's: REST's role check,
/// headers, deadline and counter (`rest::edge`, `D` = `rest::edge::Rest`), gRPC's
/// authentication, role check and counter (`grpc::gate`, `D` = `grpc::gate::Grpc`).
#[derive(Clone)]
pub(crate) struct DoorLayer<D> {
    state: AppState,
    door: std::marker::PhantomData<D>,
}

impl<D> DoorLayer<D> {
    pub(crate) fn new(state: AppState) -> Self {
        let door = std::marker::PhantomData;
        Self { state, door }
    }
}

impl<S, D> tower::Layer<S> for DoorLayer<D> {
    type Service = Door<S, D>;

    fn layer(&self, inner: S) -> Door<S, D> {
        let (state, door) = (self.state.clone(), std::marker::PhantomData);
        Door { inner, state, door }
    }
}

/// The service a [`DoorLayer`] puts around the routes: the routes and the state they share.
#[derive(Clone)]
pub(crate) struct Door<S, D> {
    pub(crate) inner: S,
    pub(crate) state: AppState,
    /// Which door: the type naming the `tower::Service` it is.
    door: std::marker::PhantomData<D>,
}

/// A built application: bound, not yet serving.
pub struct Application {
    state: AppState,
    http: tokio::net::TcpListener,
    grpc: tokio::net::TcpListener,
    stop: tokio::sync::watch::Sender<bool>,
    tls: Option<crate::tls::ServerTls>,
    /// The admin token created on a first start with no users (printed once, never stored).
    pub first_admin_token: Option<String>,
    /// The database, absolute.
    db_path: PathBuf,
    /// Held until the application is dropped (after the database is closed): one server per
    /// database.
    _db_lock: DbLock,
    /// How long raw telemetry and pressure maps are kept (`with_retention`).
    retention: crate::retention::Retention,
    /// The fleet to sync to (`with_fleet_sync`).
    fleet: Option<crate::fleet::sync::SyncConfig>,
}

impl Application {
    /// Takes the database's lock (refusing when another server holds it), opens the database
    /// (creating it on a first start), starts the robot and binds both listeners.
    pub async fn build(config: ServeConfig) -> anyhow::Result<Self> {
        // Refused before anything is opened: a misconfigured deployment changes nothing.
        crate::tls::check_bind(
            config.http,
            config.grpc,
            config.tls.is_some(),
            config.insecure_http,
        )?;
        let tls = config
            .tls
            .as_ref()
            .map(crate::tls::ServerTls::load)
            .transpose()?;
        survive_file_size_limit();
        let db_path = std::path::absolute(&config.db)
            .with_context(|| format!("the database path {}", config.db.display()))?;
        if let Some(dir) = db_path.parent() {
            crate::db::create_private_dir(dir)
                .with_context(|| format!("creating the database directory {}", dir.display()))?;
        }
        let db_lock = DbLock::acquire(&db_path)?;
        let db = Db::open(&db_path)
            .await
            .with_context(|| format!("opening the database {}", db_path.display()))?;
        // A witness outside the database: a later head must extend this one (docs/SECURITY.md).
        let (audit_entries, audit_head) = db.audit_head().await?;
        tracing::info!(entries = audit_entries, head = %audit_head, "audit chain head");
        let auth = Arc::new(Auth::new(db.clone()));
        let first_admin_token = if db.active_user_count().await? == 0 {
            Some(
                auth.create("admin", Role::Admin)
                    .await
                    .context("creating the first admin token")?,
            )
        } else {
            None
        };
        let robot = Robot::start(config.robot, db)
            .await
            .context("starting the robot")?;
        let http = tokio::net::TcpListener::bind(config.http)
            .await
            .with_context(|| format!("binding REST to {}", config.http))?;
        let grpc = tokio::net::TcpListener::bind(config.grpc)
            .await
            .with_context(|| format!("binding gRPC to {}", config.grpc))?;
        let (stop, stopping) = tokio::sync::watch::channel(false);
        let state = AppState(Arc::new(Shared {
            records: Arc::new(robot.db().clone()),
            robot,
            auth,
            started: Instant::now(),
            metrics: Arc::new(crate::metrics::Metrics::default()),
            stopping,
            fleet_sync: Arc::default(),
            proxies: Arc::new(crate::proxy::TrustedProxies::default()),
        }));
        Ok(Self {
            state,
            http,
            grpc,
            stop,
            tls,
            first_admin_token,
            db_path,
            _db_lock: db_lock,
            retention: crate::retention::Retention::default(),
            fleet: None,
        })
    }

    /// Sets how long raw telemetry and pressure maps are kept (the default is
    /// `retention::DEFAULT_RETAIN_RAW_DAYS`); the server prunes at start and periodically.
    pub fn with_retention(mut self, retention: crate::retention::Retention) -> Self {
        self.retention = retention;
        self
    }

    /// Syncs the records to a fleet server while serving (none: records stay on the robot).
    pub fn with_fleet_sync(mut self, fleet: Option<crate::fleet::sync::SyncConfig>) -> Self {
        self.fleet = fleet;
        self
    }

    /// Believes `X-Forwarded-For` from these peers (reverse proxies) for the client address of
    /// per-client limits and their logs; none by default.
    pub fn with_trusted_proxies(mut self, proxies: crate::proxy::TrustedProxies) -> Self {
        Arc::make_mut(&mut self.state.0).proxies = Arc::new(proxies);
        self
    }

    /// The database file, absolute.
    pub fn db_path(&self) -> &Path {
        &self.db_path
    }

    /// The REST address bound.
    pub fn http_addr(&self) -> std::io::Result<SocketAddr> {
        self.http.local_addr()
    }

    /// The gRPC address bound.
    pub fn grpc_addr(&self) -> std::io::Result<SocketAddr> {
        self.grpc.local_addr()
    }

    /// Whether both listeners serve TLS, and whether gRPC clients need a certificate.
    pub fn tls(&self) -> (bool, bool) {
        self.tls.as_ref().map_or((false, false), |t| (true, t.mtls))
    }

    /// The shared state (for in-process tests and benchmarks).
    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// Serves until `shutdown` resolves, then shuts the robot down safely.
    pub async fn run_until(
        self,
        shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        let rest = crate::rest::router(self.state.clone());
        let grpc_state = self.state.clone();
        let grpc = crate::grpc::serve(
            self.state.clone(),
            self.grpc,
            self.tls.as_ref().map(|t| t.grpc.clone()),
            async move {
                grpc_state.stopped().await;
            },
        );
        let http_state = self.state.clone();
        let http_stopped = async move {
            http_state.stopped().await;
        };
        let make_service = rest.into_make_service_with_connect_info::<SocketAddr>();
        let http_listener = self.http;
        let http_tls = self.tls.map(|t| t.rest);
        // The same axum server with and without TLS, under the connection cap and the head and
        // idle timeouts (`crate::connections`): with TLS they apply to the decrypted stream, once
        // the handshake is complete. `tap_io` (a no-op) is what lets axum hand the peer's
        // SocketAddr to the per-client limits for these listener types.
        let http = async move {
            use axum::serve::ListenerExt as _;
            let limits = crate::connections::Limits::default();
            match http_tls {
                None => {
                    let listener = crate::connections::GuardedListener::new(
                        http_listener,
                        crate::connections::Protocol::Http1,
                        limits,
                    )
                    .tap_io(|_| {});
                    axum::serve(listener, make_service)
                        .with_graceful_shutdown(http_stopped)
                        .await
                }
                Some(acceptor) => {
                    let listener = crate::connections::GuardedAfter::new(
                        crate::tls::TlsListener::new(http_listener, acceptor)?,
                        crate::connections::Protocol::Http1,
                        limits,
                    )
                    .tap_io(|_| {});
                    axum::serve(listener, make_service)
                        .with_graceful_shutdown(http_stopped)
                        .await
                }
            }
        };
        let retention_state = self.state.clone();
        let retention = tokio::spawn(crate::retention::run_periodically(
            self.state.robot.db().clone(),
            self.retention,
            async move { retention_state.stopped().await },
        ));
        let sync = match self.fleet {
            None => None,
            Some(config) => {
                crate::fleet::sync::enable(self.state.robot.db())
                    .await
                    .context("enabling the fleet sync")?;
                let sync_state = self.state.clone();
                let robot = self.state.robot.clone();
                Some(tokio::spawn(crate::fleet::sync::run(
                    self.state.robot.db().clone(),
                    config,
                    self.state.fleet_sync.clone(),
                    move || {
                        // By name: a fleet server of another version may number phases
                        // differently (`phase_code` kept for fleets that read only it).
                        let code = robot.snapshot().phase;
                        serde_json::json!({
                            "phase": robot_core::control::Phase::from_code(code).name(),
                            "phase_code": code,
                            "transfer": robot.current_transfer(),
                        })
                    },
                    async move { sync_state.stopped().await },
                )))
            }
        };
        let stop = self.stop;
        let trigger = tokio::spawn(async move {
            shutdown.await;
            let _ = stop.send(true);
        });
        let served = tokio::try_join!(async { http.await.context("REST server") }, async {
            grpc.await.context("gRPC server")
        });
        trigger.abort();
        let _ = retention.await;
        if let Some(sync) = sync {
            let _ = sync.await;
        }
        tracing::info!("stopping: bringing the robot to a braked hold");
        self.state.robot.shut_down().await;
        self.state.robot.db().close().await;
        served.map(|_| ())
    }

    /// Serves until SIGTERM or Ctrl-C (handlers installed by this call; see [`shutdown_signal`]).
    pub async fn run_until_stopped(self) -> anyhow::Result<()> {
        self.run_until(shutdown_signal()).await
    }
}

/// SIGXFSZ on Linux (signal(7)).
#[cfg(unix)]
const SIGXFSZ: i32 = 25;

/// A write past the process's file-size limit (`ulimit -f`, a quota-like full disk) raises
/// SIGXFSZ, whose default action kills the process. Handled, the write fails with EFBIG instead,
/// and the safety log holds its records and refuses motion as for any failing disk.
fn survive_file_size_limit() {
    #[cfg(unix)]
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::from_raw(SIGXFSZ)) {
        Ok(mut s) => {
            tokio::spawn(async move {
                while s.recv().await.is_some() {
                    tracing::error!("a write went past the file-size limit: it failed");
                }
            });
        }
        Err(e) => {
            tracing::warn!(error = %e, "SIGXFSZ is not handled: a file-size limit ends the server")
        }
    }
}

/// Resolves on SIGTERM or Ctrl-C. The handlers are installed when this is called, not when it
/// is first polled: call it before saying the server is up, so that a SIGTERM that follows at
/// once (a service manager's stop, a test) shuts down cleanly instead of killing the process.
pub fn shutdown_signal() -> impl std::future::Future<Output = ()> + Send + 'static {
    #[cfg(unix)]
    let signals = {
        use tokio::signal::unix::{SignalKind, signal};
        (
            signal(SignalKind::terminate()),
            signal(SignalKind::interrupt()),
        )
    };
    async move {
        #[cfg(unix)]
        {
            let recv = |s: std::io::Result<tokio::signal::unix::Signal>| async move {
                match s {
                    Ok(mut s) => {
                        s.recv().await;
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "a stop signal cannot be handled");
                        std::future::pending::<()>().await;
                    }
                }
            };
            let (term, int) = signals;
            tokio::select! {
                _ = recv(term) => {},
                _ = recv(int) => {},
            }
        }
        #[cfg(not(unix))]
        {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}
