//! The one tower layer in front of every gRPC service (tonic's `examples/src/tower` pattern): it
//! authenticates each call from its `authorization` metadata and peer address, checks the
//! caller's role against the permission table for the method's operation, hands the user to the
//! handler in the request's extensions, and counts the finished call in the metrics by method and
//! status code. Health and reflection, which are not in the table, pass through untouched.

use super::{convert, roles};
use crate::app::{AppState, Door, DoorLayer};
use crate::auth::User;
use axum::http::{Request, Response};
use std::net::IpAddr;
use std::pin::Pin;
use std::task::{Context, Poll};
use tonic::Status;
use tonic::body::Body;
use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};

/// gRPC's door (`app::Door<S, Grpc>`): the one layer in front of every service.
#[derive(Clone, Copy)]
pub(super) enum Grpc {}

/// The layer, added once on the server.
pub(super) fn layer(state: AppState) -> DoorLayer<Grpc> {
    DoorLayer::new(state)
}

impl<S, B> tower::Service<Request<B>> for Door<S, Grpc>
where
    S: tower::Service<Request<B>, Response = Response<Body>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = Response<Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<B>) -> Self::Future {
        // The service that was polled ready is the one to call (tower's clone-and-swap).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let state = self.state.clone();
        let Some((method, operation)) = roles::operation(request.uri().path()) else {
            return Box::pin(inner.call(request));
        };
        // A value that is not visible ASCII cannot be a token: treated as no token.
        let token = crate::auth::bearer(
            request
                .headers()
                .get("authorization")
                .and_then(|v| v.to_str().ok()),
        );
        // A token checked lately needs no wait (and no copy of it); any other asks the database.
        let checked = match token.and_then(|t| state.auth.cached(t)) {
            Some(user) => Checked::Cached(user),
            None => Checked::Ask {
                token: token.map(str::to_owned),
                // Behind a trusted proxy, the client it forwarded for (crate::proxy).
                peer: peer(request.extensions()).map(|ip| {
                    let forwarded = request.headers().get_all(crate::proxy::FORWARDED_FOR);
                    state.client_address(ip, forwarded.iter().map(|v| v.to_str().ok()))
                }),
            },
        };
        Box::pin(async move {
            match admit(&state, method, operation, checked).await {
                Ok(user) => {
                    request.extensions_mut().insert(user);
                }
                Err(status) => {
                    state.metrics.record("grpc", method, code_of(&status));
                    return Ok(status.into_http());
                }
            }
            let response = inner.call(request).await?;
            // An error before the first message is a trailers-only answer, its status in the
            // headers; a reply or an opened stream has none there and counts as OK.
            let code = response
                .headers()
                .get("grpc-status")
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.parse::<u16>().ok())
                .unwrap_or(0);
            state.metrics.record("grpc", method, code);
            Ok(response)
        })
    }
}

/// The gRPC status code as the metrics count it.
fn code_of(status: &Status) -> u16 {
    u16::try_from(i32::from(status.code())).unwrap_or(u16::MAX)
}

/// The peer's address, as tonic's connection layer put it in the extensions (over TLS or not).
fn peer(extensions: &axum::http::Extensions) -> Option<IpAddr> {
    extensions
        .get::<TcpConnectInfo>()
        .and_then(TcpConnectInfo::remote_addr)
        .or_else(|| {
            extensions
                .get::<TlsConnectInfo<TcpConnectInfo>>()
                .and_then(|t| t.get_ref().remote_addr())
        })
        .map(|a| a.ip())
}

/// A call's token: the user it named when checked lately, or what the database is to be asked.
enum Checked {
    /// Checked within `auth::CACHE_TTL`.
    Cached(User),
    /// Not checked lately (or none came).
    Ask {
        token: Option<String>,
        peer: Option<IpAddr>,
    },
}

/// Authenticates a call and checks its role for the method's operation.
async fn admit(
    state: &AppState,
    method: &'static str,
    operation: crate::auth::Operation,
    checked: Checked,
) -> Result<User, Status> {
    let user = match checked {
        Checked::Cached(user) => user,
        Checked::Ask { token, peer } => state
            .auth
            .authenticate(token.as_deref(), peer)
            .await
            .map_err(|e| convert::auth_status(e, method))?,
    };
    user.may(operation)
        .map_err(|e| convert::auth_status(e, method))?;
    tracing::debug!(method, user = %crate::logsafe::escaped(&user.name), role = user.role.name(), "gRPC call");
    Ok(user)
}

/// The caller the gate let in (every method in the table passes the gate first).
pub(super) fn caller<T>(request: &tonic::Request<T>) -> Result<User, Status> {
    request
        .extensions()
        .get::<User>()
        .cloned()
        .ok_or_else(|| Status::internal("the call did not pass the authentication layer"))
}
