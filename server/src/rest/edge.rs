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
use axum::body::HttpBody as _;
use axum::extract::{MatchedPath, Request};
use axum::http::{HeaderValue, Method, StatusCode, Version, header};
use axum::response::{IntoResponse, Response};
use std::borrow::Cow;
use std::collections::HashMap;
use std::convert::Infallible;
use std::net::SocketAddr;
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

impl<S> tower::Service<Request> for Door<S, Rest>
where
    S: tower::Service<Request, Response = Response, Error = Infallible> + Clone + Send + 'static,
    S::Future: Send + Unpin + 'static,
{
    type Response = Response;
    type Error = Infallible;
    type Future = Answer<S::Future>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: Request) -> Answer<S::Future> {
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
            // HTTP/1 with a body: a length above zero or a transfer encoding.
            has_body: req.version() <= Version::HTTP_11 && !req.body().is_end_stream(),
            api: req.uri().path().starts_with("/api/"),
            metrics: self.state.metrics.clone(),
            method: req.method().clone(),
            started: Instant::now(),
        };
        let state = self.admit(matched.is_some(), route, req);
        let (called, deadline, finish) = (finish.started, None, Some(finish));
        Answer {
            state,
            called,
            deadline,
            finish,
        }
    }
}

/// The route called, a panic in the call answered as a 500.
fn call<S: tower::Service<Request>>(inner: &mut S, req: Request) -> State<S::Future> {
    match catch_unwind(AssertUnwindSafe(|| inner.call(req))) {
        Ok(route) => State::Route(route),
        Err(panic) => State::Ready(Some(super::panic_response(panic))),
    }
}

/// The answer: the route's (a panic in it a 500, none within [`REQUEST_TIMEOUT`] of the call a
/// 503 `timeout`; the deadline bounds the head, not a stream's body) or the edge's, then
/// [`Finish`]. Not an `async` block, which axum would box holding the route's future and a
/// timer twice over (a large allocation a request); the timer is made only if the route waits.
pub(super) struct Answer<F> {
    state: State<F>,
    called: Instant,
    deadline: Option<Pin<Box<tokio::time::Sleep>>>,
    finish: Option<Finish>,
}

enum State<F> {
    Route(F),
    /// The token is being checked against the database; then the route, or a refusal.
    Check(Pin<Box<dyn Future<Output = State<F>> + Send>>),
    Ready(Option<Response>),
}

impl<F: Future<Output = Result<Response, Infallible>> + Unpin> Future for Answer<F> {
    type Output = Result<Response, Infallible>;

    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        let this = &mut *self;
        let polled = catch_unwind(AssertUnwindSafe(|| {
            loop {
                match &mut this.state {
                    State::Route(route) => {
                        break Pin::new(route)
                            .poll(cx)
                            .map(|r| r.unwrap_or_else(|e| match e {}));
                    }
                    State::Ready(response) => {
                        break Poll::Ready(response.take().unwrap_or_default());
                    }
                    State::Check(check) => match check.as_mut().poll(cx) {
                        Poll::Ready(next) => (this.state, this.called) = (next, Instant::now()),
                        Poll::Pending => break Poll::Pending,
                    },
                }
            }
        }));
        let response = match polled {
            Ok(Poll::Ready(response)) => response,
            Err(panic) => super::panic_response(panic),
            Ok(Poll::Pending) if matches!(this.state, State::Check(_)) => return Poll::Pending,
            Ok(Poll::Pending) => {
                let at = tokio::time::Instant::from_std(this.called + REQUEST_TIMEOUT);
                let deadline = this
                    .deadline
                    .get_or_insert_with(|| Box::pin(tokio::time::sleep_until(at)));
                if deadline.as_mut().poll(cx).is_pending() {
                    return Poll::Pending;
                }
                let s = REQUEST_TIMEOUT.as_secs();
                let message = format!("the request took longer than {s} s; try again");
                ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "timeout", message).into_response()
            }
        };
        this.state = State::Ready(None);
        Poll::Ready(Ok(match this.finish.take() {
            Some(finish) => finish.apply(response),
            None => response,
        }))
    }
}

impl<S> Door<S, Rest>
where
    S: tower::Service<Request, Response = Response, Error = Infallible> + Clone + Send + 'static,
    S::Future: Send + Unpin + 'static,
{
    /// The role check, before any handler (or body parsing) runs: authenticates the bearer token,
    /// checks the role against the matrix and hands the user to the route in the extensions.
    fn admit(
        &mut self,
        matched: bool,
        route: Option<&Route>,
        mut req: Request,
    ) -> State<S::Future> {
        // No route: the 404 fallback answers.
        if !matched {
            return call(&mut self.inner, req);
        }
        let Some(route) = route else {
            let path = req
                .extensions()
                .get::<MatchedPath>()
                .map(MatchedPath::as_str);
            tracing::error!(route = ?path, method = %req.method(), "a route missing from the REST role matrix");
            let refusal = ApiError::new(StatusCode::FORBIDDEN, "forbidden", "no role may do this");
            return State::Ready(Some(refusal.into_response()));
        };
        // A public route, or a known route with another method (the 405 fallback answers).
        let Some(operation) = route.operation(req.method()).filter(|_| !route.public) else {
            return call(&mut self.inner, req);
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
                    call(&mut self.inner, req)
                }
                Err(e) => State::Ready(Some(ApiError::from(e).into_response())),
            };
        }
        // The token was not checked lately: ask the database.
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
        // The service that was polled ready is the one to call (tower's clone-and-swap).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let auth = self.state.auth.clone();
        State::Check(Box::pin(async move {
            let user = auth
                .authenticate(token.as_deref(), peer)
                .await
                .and_then(|u| u.may(operation).map(|()| u));
            match user {
                Ok(user) => {
                    req.extensions_mut().insert(user);
                    call(&mut inner, req)
                }
                Err(e) => State::Ready(Some(ApiError::from(e).into_response())),
            }
        }))
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A route's answer through [`Answer`] (without the finish), the route called at `called`.
    async fn answer(
        route: impl Future<Output = Response> + Send + 'static,
        called: Instant,
    ) -> Response {
        let state = State::Route(Box::pin(async { Ok(route.await) }));
        let (deadline, finish) = (None, None);
        let answer = Answer {
            state,
            called,
            deadline,
            finish,
        };
        answer.await.unwrap_or_else(|e| match e {})
    }

    #[tokio::test]
    async fn a_panic_is_a_500_and_a_route_past_its_deadline_a_503_timeout() {
        let now = Instant::now();
        let ok = answer(async { StatusCode::OK.into_response() }, now).await;
        assert_eq!(ok.status(), StatusCode::OK);
        let panics = answer(async { panic!("boom") }, now).await;
        assert_eq!(panics.status(), StatusCode::INTERNAL_SERVER_ERROR);
        // Called a whole deadline ago and still waiting: the timer made on the first wait has
        // already fired.
        let late = answer(std::future::pending(), now - REQUEST_TIMEOUT).await;
        assert_eq!(late.status(), StatusCode::SERVICE_UNAVAILABLE);
        let body = axum::body::to_bytes(late.into_body(), 1 << 10)
            .await
            .unwrap();
        assert!(String::from_utf8_lossy(&body).contains("\"timeout\""));
    }
}
