//! The REST edge: the tower layer every route is served through, written as a plain service
//! rather than `axum::middleware::from_fn` (which boxes a fresh copy of the whole layer chain
//! beneath it for every request, state included).
//!
//! The layer ([`layer`]), around every route and the fallback: the role check (the bearer token
//! against [`Operation::roles`], from the route table); then the route, a panic in it answered
//! as a 500 and an answer later than [`REQUEST_TIMEOUT`] as a 503 `timeout`; then on the answer
//! the API headers, `Connection: close` on a refusal of a request with a body, the request
//! counter and a debug log line (method, route, status, latency). A token checked within
//! `auth::CACHE_TTL` is let through without waiting; only a token not seen lately waits for the
//! database. One layer, not one each: `Router::layer` wraps every route in each layer
//! separately, and every level costs each request a boxed clone of the route and a boxed future.

use super::error::ApiError;
use super::{PUBLIC, REQUEST_TIMEOUT, ROLE_MATRIX};
use crate::app::{AppState, Door, DoorLayer};
use crate::auth::Operation;
use axum::extract::{MatchedPath, Request};
use axum::http::{HeaderValue, Method, StatusCode, Version, header};
use axum::response::{IntoResponse, Response};
use std::borrow::Cow;
use std::collections::HashMap;
use std::convert::Infallible;
use std::net::{IpAddr, SocketAddr};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::Instant;

/// A route the router serves, as the edge knows it.
#[derive(Debug)]
struct Route {
    /// The template, `'static` (the metrics' label).
    path: &'static str,
    /// (method, operation) for each method the matrix lists; none for a public route.
    operations: Vec<(&'static str, Operation)>,
    /// Served without a token (health, metrics, the document, the web app).
    public: bool,
}

/// Every route by template: the public ones and the role matrix's.
fn routes() -> &'static HashMap<&'static str, Route> {
    static ROUTES: OnceLock<HashMap<&'static str, Route>> = OnceLock::new();
    ROUTES.get_or_init(|| {
        let mut routes = HashMap::new();
        for path in PUBLIC.into_iter().chain(crate::web::ROUTES) {
            routes.insert(
                path,
                Route {
                    path,
                    operations: Vec::new(),
                    public: true,
                },
            );
        }
        for &(method, path, operation) in ROLE_MATRIX {
            routes
                .entry(path)
                .or_insert(Route {
                    path,
                    operations: Vec::new(),
                    public: false,
                })
                .operations
                .push((method, operation));
        }
        routes
    })
}

/// The operation a route is, `None` if the matrix does not list it (HEAD is GET).
#[cfg(test)]
pub(super) fn operation(method: &Method, path: &str) -> Option<Operation> {
    routes().get(path).and_then(|r| r.operation(method))
}

impl Route {
    fn operation(&self, method: &Method) -> Option<Operation> {
        let method = if method == Method::HEAD {
            "GET"
        } else {
            method.as_str()
        };
        self.operations
            .iter()
            .find(|(m, _)| *m == method)
            .map(|(_, op)| *op)
    }
}

/// REST's door (`app::Door<S, Rest>`): the layer around every route.
#[derive(Clone, Copy)]
pub(super) enum Rest {}

/// The layer around every route: the role check, the deadline and panic catch, the API headers,
/// connection-close on a refusal and the request counter.
pub(super) fn layer(state: AppState) -> DoorLayer<Rest> {
    DoorLayer::new(state)
}

type Answer = Pin<Box<dyn Future<Output = Result<Response, Infallible>> + Send>>;

/// What the role check decided before any handler (or body parsing) runs.
enum Admission {
    /// On to the route (the user in the extensions if it needed one).
    Pass,
    /// Refused here.
    Refuse(Response),
    /// The token was not checked lately: ask the database.
    Check {
        operation: Operation,
        token: Option<String>,
        peer: Option<IpAddr>,
    },
}

impl<S> tower::Service<Request> for Door<S, Rest>
where
    S: tower::Service<Request, Response = Response, Error = Infallible> + Clone + Send + 'static,
    S::Future: Send + 'static,
{
    type Response = Response;
    type Error = Infallible;
    type Future = Answer;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: Request) -> Answer {
        let matched = req
            .extensions()
            .get::<MatchedPath>()
            .map(MatchedPath::as_str);
        let route = matched.and_then(|p| routes().get(p));
        let finish = Finish {
            // The route's own `&'static str`; a matched route outside the table (a bug, refused
            // below) is counted under its template all the same.
            route: match (route, matched) {
                (Some(r), _) => Cow::Borrowed(r.path),
                (None, Some(p)) => Cow::Owned(p.to_string()),
                (None, None) => Cow::Borrowed("unmatched"),
            },
            has_body: has_body(&req),
            api: req.uri().path().starts_with("/api/"),
            metrics: self.state.metrics.clone(),
            method: req.method().clone(),
            started: Instant::now(),
        };
        match self.admit(matched.is_some(), route, &mut req) {
            Admission::Pass => {
                let answer = guarded(catch_unwind(AssertUnwindSafe(|| self.inner.call(req))));
                Box::pin(async move { Ok(finish.apply(answer.await)) })
            }
            Admission::Refuse(response) => Box::pin(std::future::ready(Ok(finish.apply(response)))),
            Admission::Check {
                operation,
                token,
                peer,
            } => {
                // The service that was polled ready is the one to call (tower's clone-and-swap).
                let clone = self.inner.clone();
                let mut inner = std::mem::replace(&mut self.inner, clone);
                let auth = self.state.auth.clone();
                Box::pin(async move {
                    let user = auth
                        .authenticate(token.as_deref(), peer)
                        .await
                        .and_then(|u| u.may(operation).map(|()| u));
                    let response = match user {
                        Ok(user) => {
                            req.extensions_mut().insert(user);
                            guarded(catch_unwind(AssertUnwindSafe(|| inner.call(req)))).await
                        }
                        Err(e) => ApiError::from(e).into_response(),
                    };
                    Ok(finish.apply(response))
                })
            }
        }
    }
}

impl<S> Door<S, Rest> {
    /// The role check: authenticates the bearer token and checks the role against the matrix,
    /// and hands the user to the handler.
    fn admit(&self, matched: bool, route: Option<&Route>, req: &mut Request) -> Admission {
        // No route: the 404 fallback answers.
        if !matched {
            return Admission::Pass;
        }
        let Some(route) = route else {
            let path = req
                .extensions()
                .get::<MatchedPath>()
                .map(MatchedPath::as_str);
            tracing::error!(route = ?path, method = %req.method(), "a route missing from the REST role matrix");
            return Admission::Refuse(
                ApiError::new(StatusCode::FORBIDDEN, "forbidden", "no role may do this")
                    .into_response(),
            );
        };
        if route.public {
            return Admission::Pass;
        }
        // A known route with another method: the 405 fallback answers.
        let Some(operation) = route.operation(req.method()) else {
            return Admission::Pass;
        };
        // The scheme is case-insensitive (RFC 9110).
        let token = crate::auth::bearer_any_case(
            req.headers()
                .get(header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok()),
        );
        if let Some(user) = token.and_then(|t| self.state.auth.cached(t)) {
            return match user.may(operation) {
                Ok(()) => {
                    req.extensions_mut().insert(user);
                    Admission::Pass
                }
                Err(e) => Admission::Refuse(ApiError::from(e).into_response()),
            };
        }
        let token = token.map(str::to_owned);
        let peer = req
            .extensions()
            .get::<axum::extract::ConnectInfo<SocketAddr>>()
            .map(|c| {
                // Behind a trusted proxy, the client it forwarded for (crate::proxy).
                let forwarded = req.headers().get_all(crate::proxy::FORWARDED_FOR);
                self.state
                    .client_address(c.0.ip(), forwarded.iter().map(|v| v.to_str().ok()))
            });
        Admission::Check {
            operation,
            token,
            peer,
        }
    }
}

/// Whether a request carries a body (HTTP/1: a length above zero or a transfer encoding).
fn has_body(req: &Request) -> bool {
    let h = req.headers();
    req.version() <= Version::HTTP_11
        && (h.contains_key(header::TRANSFER_ENCODING)
            || h.get(header::CONTENT_LENGTH)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.trim().parse::<u64>().ok())
                .is_some_and(|n| n > 0))
}

/// What is done to every answer on its way out.
struct Finish {
    route: Cow<'static, str>,
    has_body: bool,
    api: bool,
    metrics: Arc<crate::metrics::Metrics>,
    method: Method,
    started: Instant,
}

impl Finish {
    fn apply(self, mut response: Response) -> Response {
        // Every `/api/` answer (records, patient data, errors, the event stream) is marked not
        // to be stored by a browser or a proxy (`Cache-Control: no-store`, a shared ward tablet
        // keeps no copy) and not to be content-sniffed (`X-Content-Type-Options: nosniff`); a
        // handler's own `Cache-Control` stands.
        if self.api {
            let h = response.headers_mut();
            h.entry(header::CACHE_CONTROL)
                .or_insert(HeaderValue::from_static("no-store"));
            h.insert(
                header::X_CONTENT_TYPE_OPTIONS,
                HeaderValue::from_static("nosniff"),
            );
        }
        // A refusal may come before the request body was read (the role check, a bad path);
        // hyper then closes the connection after the answer, and a client that reused it would
        // see a reset. Saying `Connection: close` in such answers lets clients open a new
        // connection instead.
        let status = response.status();
        if self.has_body && (status.is_client_error() || status.is_server_error()) {
            response
                .headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        let (method, route, started) = (&self.method, &self.route, self.started);
        let latency = || started.elapsed().as_secs_f64() * 1e3;
        tracing::debug!(%method, %route, status = status.as_u16(), latency_ms = latency(), "answered");
        self.metrics.record("http", self.route, status.as_u16());
        response
    }
}

/// The route's answer to a call of it: a panic in it is a 500 (which passes the edge as any answer
/// does: counted, with the API headers), an answer later than [`REQUEST_TIMEOUT`] a 503 JSON
/// error (`timeout`). The deadline bounds the time to the answer's head: a stream's body (the
/// event stream) runs for as long as its client stays.
async fn guarded<F>(called: std::thread::Result<F>) -> Response
where
    F: Future<Output = Result<Response, Infallible>> + Send,
{
    let answer = match called {
        Ok(answer) => answer,
        Err(panic) => return super::panic_response(panic),
    };
    let mut answer = std::pin::pin!(answer);
    let caught = std::future::poll_fn(|cx| {
        match catch_unwind(AssertUnwindSafe(|| answer.as_mut().poll(cx))) {
            Ok(Poll::Ready(Ok(response))) => Poll::Ready(response),
            Ok(Poll::Pending) => Poll::Pending,
            Err(panic) => Poll::Ready(super::panic_response(panic)),
        }
    });
    tokio::time::timeout(REQUEST_TIMEOUT, caught)
        .await
        .unwrap_or_else(|_| {
            let s = REQUEST_TIMEOUT.as_secs();
            let message = format!("the request took longer than {s} s; try again");
            ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "timeout", message).into_response()
        })
}
