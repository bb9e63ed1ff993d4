//! The gRPC API (package `nursebot.v1`, `proto/nursebot/v1/nursebot.proto`) over the shared
//! application core: robot control, telemetry, simulation, kinematics and records, with gRPC
//! health (every service SERVING) and reflection.
//!
//! Every call passes one tower layer (`grpc/gate.rs`) that authenticates it from its
//! `authorization` metadata and its peer address, checks it against the one permission table (the
//! method's operation, [`grpc_role_matrix`]) and counts it in the metrics by method and status
//! code; the handlers only read the caller it let in. Streams end when their client goes away or the server shuts down; a slow client
//! only ever slows its own stream, never the control loop.

mod bearer;
mod control;
mod convert;
mod gate;
mod kinematics;
mod records;
mod roles;
mod simulation;
mod telemetry;

pub use bearer::{AuthedChannel, Bearer};
pub use roles::{allowed_roles, grpc_role_matrix};

/// Entry points for the fuzz targets and their regression tests (`fuzz/`): arbitrary bytes
/// decoded as a request message and turned into domain values as the handlers do, without the
/// database, the lease or the control loop.
#[doc(hidden)]
pub mod fuzzing {
    use super::{convert, kinematics};
    use crate::proto as pb;
    use prost::Message;
    use robot_core::hardware::sim::InjectedFault;
    use robot_core::plan::{Patient, Planner, TransferRequest};
    use tonic::Status;

    /// The messages a target can decode; the first byte of the input picks one.
    pub const MESSAGES: usize = 6;

    fn decoded<M: Message + Default>(bytes: &[u8]) -> Result<M, Status> {
        M::decode(bytes).map_err(|e| Status::invalid_argument(e.to_string()))
    }

    /// Decodes `bytes` as message `which` (mod [`MESSAGES`]) and converts it as its handler does:
    /// plans a `PlanTransferRequest` that converts, answers a `PoseRequest` or a
    /// `ForwardKinematicsRequest` with the handler's own code, parses an `InjectFaultRequest`'s
    /// spec.
    pub fn command(planner: &Planner, which: u8, bytes: &[u8]) -> Result<(), Status> {
        let robot = planner.robot();
        match usize::from(which) % MESSAGES {
            0 => {
                let r: pb::PlanTransferRequest = decoded(bytes)?;
                let patient = Patient::new(r.height_mm, r.weight_kg, robot)
                    .map_err(|e| convert::robot_status(e.into()))?;
                let from = convert::surface(r.from.as_ref(), "from", robot)?;
                let to = convert::surface(r.to.as_ref(), "to", robot)?;
                let request = TransferRequest::new(patient, from, to, r.distance_m, robot)
                    .map_err(|e| convert::robot_status(e.into()))?;
                let plan = planner
                    .plan(&request, &planner.parked())
                    .map_err(|e| convert::robot_status(e.into()))?;
                let _ = convert::planned_stages(&plan);
            }
            1 => {
                let r: pb::StartTransferRequest = decoded(bytes)?;
                convert::surface(r.from.as_ref(), "from", robot)?;
                convert::surface(r.to.as_ref(), "to", robot)?;
            }
            2 => {
                let r: pb::SurfaceCommand = decoded(bytes)?;
                convert::surface(r.surface.as_ref(), "surface", robot)?;
            }
            3 => {
                kinematics::pose_reply(planner.mechanism(), &decoded(bytes)?)?;
            }
            4 => {
                kinematics::forward_kinematics_reply(planner.mechanism(), &decoded(bytes)?)?;
            }
            _ => {
                let r: pb::InjectFaultRequest = decoded(bytes)?;
                InjectedFault::parse(r.spec.trim()).map_err(Status::invalid_argument)?;
            }
        }
        Ok(())
    }
}

use crate::app::AppState;
use crate::proto::{
    kinematics_server::KinematicsServer, records_server::RecordsServer,
    robot_control_server::RobotControlServer, simulation_server::SimulationServer,
    telemetry_server::TelemetryServer,
};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tonic::{Request, Status};

/// HTTP/2 keep-alive pings, so streams to a vanished client end (ours).
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
/// How long a keep-alive ping may go unanswered (ours).
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);

/// What every service holds, and the one type that serves them all: the application state, the
/// shutdown signal its streams watch, and the kinematics' workspace gate.
#[derive(Clone)]
struct Ctx {
    state: AppState,
    stop: watch::Receiver<bool>,
    /// One workspace analysis at a time: a fine grid takes minutes of CPU.
    workspace: std::sync::Arc<tokio::sync::Semaphore>,
}

/// Serves gRPC on a listener (over TLS when `tls` is given) until `shutdown` resolves. Open streams are ended first, so a
/// graceful shutdown never waits on a client that keeps a stream open.
pub async fn serve(
    state: AppState,
    listener: tokio::net::TcpListener,
    tls: Option<tonic::transport::ServerTlsConfig>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let (stop_tx, stop) = watch::channel(false);
    let ctx = Ctx {
        state,
        stop,
        workspace: std::sync::Arc::new(tokio::sync::Semaphore::new(1)),
    };

    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<RobotControlServer<Ctx>>().await;
    reporter.set_serving::<TelemetryServer<Ctx>>().await;
    reporter.set_serving::<SimulationServer<Ctx>>().await;
    reporter.set_serving::<KinematicsServer<Ctx>>().await;
    reporter.set_serving::<RecordsServer<Ctx>>().await;
    // Both reflection services: v1, and v1alpha for the clients that still ask only for it
    // (Python's grpcio-reflection, many GUI tools).
    let reflection_builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection = reflection_builder().build_v1()?;
    let reflection_v1alpha = reflection_builder().build_v1alpha()?;

    // Commands and heartbeats are small writes that must not wait for Nagle. The connections
    // are capped and timed (`crate::connections`): a client that never finishes its preface, or
    // goes silent, is closed.
    let incoming = crate::connections::GuardedListener::new(
        listener,
        crate::connections::Protocol::Http2,
        crate::connections::Limits::default(),
    )
    .into_stream(true);
    let shutdown = async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    };
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder.tls_config(tls)?;
    }
    builder
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .max_concurrent_streams(Some(crate::connections::MAX_STREAMS_PER_CONNECTION))
        // Outermost: auth and metrics for every call, counting the status the client gets.
        .layer(gate::layer(ctx.state.clone()))
        .layer(tower::util::MapResponseLayer::new(undecodable_is_invalid))
        .add_service(health)
        .add_service(reflection)
        .add_service(reflection_v1alpha)
        .add_service(RobotControlServer::new(ctx.clone()))
        .add_service(TelemetryServer::new(ctx.clone()))
        .add_service(SimulationServer::new(ctx.clone()))
        .add_service(KinematicsServer::new(ctx.clone()))
        .add_service(RecordsServer::new(ctx))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await?;
    Ok(())
}

/// What tonic's protobuf decoder says (as the start of `grpc-message`, percent-encoded) when a
/// request's bytes are not the message the method takes.
const DECODE_FAILURE: &str = "failed to decode Protobuf message";

/// tonic answers a request it cannot decode with INTERNAL; it is the caller's bad input, so it
/// is INVALID_ARGUMENT (the message, saying what could not be decoded, stays). Every request
/// here is one message, decoded before the handler runs, so the status is in the headers.
fn undecodable_is_invalid(
    mut response: axum::http::Response<tonic::body::Body>,
) -> axum::http::Response<tonic::body::Body> {
    let h = response.headers_mut();
    let internal = h.get("grpc-status").is_some_and(|v| v.as_bytes() == b"13");
    let undecodable = h.get("grpc-message").is_some_and(|v| {
        String::from_utf8_lossy(v.as_bytes())
            .replace("%20", " ")
            .starts_with(DECODE_FAILURE)
    });
    if internal && undecodable {
        h.insert("grpc-status", axum::http::HeaderValue::from_static("3"));
    }
    response
}

/// Resolves once the server is shutting down (or can no longer say).
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// Resolves once the token a call came with is revoked: its streams end on it.
fn until_revoked<T>(state: &AppState, request: &Request<T>) -> impl Future<Output = ()> + use<T> {
    state.auth.until_revoked(crate::auth::bearer(
        request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok()),
    ))
}

/// The status a stream ends with when its token is revoked.
fn revoked() -> Status {
    Status::unauthenticated("the token was revoked; this stream has ended")
}

/// The status a stream ends with when the server shuts down.
fn shutting_down() -> Status {
    Status::unavailable("the server is shutting down; reconnect when it is back")
}

/// Sends one stream item, waiting for a slow client but not past shutdown. Returns whether the
/// stream goes on.
async fn deliver<T>(
    tx: &mpsc::Sender<Result<T, Status>>,
    item: T,
    stop: &mut watch::Receiver<bool>,
) -> bool {
    tokio::select! {
        sent = tx.send(Ok(item)) => sent.is_ok(),
        () = stopped(stop) => {
            let _ = tx.try_send(Err(shutting_down()));
            false
        }
    }
}

/// A stream rate from a request: 0 gives `default`, more than `max` is capped to it, anything
/// else not above 0 is refused naming `field`.
fn stream_rate(raw: f64, default: f64, max: f64, field: &str) -> Result<f64, Status> {
    if raw == 0.0 {
        return Ok(default);
    }
    if !(raw > 0.0) {
        return Err(convert::invalid(
            field,
            format!("{raw} must be above 0 and at most {max} Hz (0 for the default {default} Hz)"),
        ));
    }
    Ok(raw.min(max))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_rates_default_cap_and_refuse() {
        assert_eq!(stream_rate(0.0, 10.0, 100.0, "rate_hz").unwrap(), 10.0);
        assert_eq!(stream_rate(5.0, 10.0, 100.0, "rate_hz").unwrap(), 5.0);
        assert_eq!(stream_rate(1e9, 10.0, 100.0, "rate_hz").unwrap(), 100.0);
        let e = stream_rate(-1.0, 10.0, 100.0, "rate_hz").unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().starts_with("rate_hz"), "{}", e.message());
        assert!(stream_rate(f64::NAN, 10.0, 100.0, "rate_hz").is_err());
    }
}
