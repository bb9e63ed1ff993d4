//! The REST side of the end-to-end tests: a client that reports every status instead of failing
//! on 4xx/5xx, its answers, the lease holder's heartbeat on a thread, and the few calls most tests
//! begin with (a patient, the phase).

use crate::TestServer;
use serde_json::{Value, json};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The longest one request may take (the machine is shared and busy).
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);
/// How often [`Heartbeat`] beats: well inside the server's 500 ms heartbeat timeout, with room for
/// a slow answer on a loaded machine.
pub const HEARTBEAT_EVERY: Duration = Duration::from_millis(100);

/// One answer.
#[derive(Debug)]
pub struct Reply {
    /// The status code.
    pub status: u16,
    /// The headers, in the order they came.
    pub headers: Vec<(String, String)>,
    /// The body.
    pub text: String,
}

impl Reply {
    /// The body as JSON; fails the test when it is not.
    pub fn json(&self) -> Value {
        serde_json::from_str(&self.text)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {:?} {}", self.status, self.text))
    }

    /// A header's value (the name in any case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }

    /// The error body's field.
    pub fn field(&self) -> String {
        self.json()["error"]["field"]
            .as_str()
            .unwrap_or_default()
            .to_string()
    }
}

/// A REST client that reports every status instead of failing on 4xx/5xx.
#[derive(Clone)]
pub struct Client {
    agent: ureq::Agent,
    base: String,
}

impl Client {
    /// A client of this server's REST port.
    pub fn new(server: &TestServer) -> Self {
        Self::at(server.url(""))
    }

    /// A client of any base URL: another server (the fleet's), or `""` to give whole URLs as
    /// paths.
    pub fn at(base: impl Into<String>) -> Self {
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(REQUEST_TIMEOUT))
            .build()
            .into();
        Self {
            agent,
            base: base.into(),
        }
    }

    /// `METHOD PATH` with a bearer token and a JSON body when given.
    pub fn request(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<&str>,
    ) -> Reply {
        self.request_with(method, path, token, body, &[])
    }

    /// As [`request`](Self::request), with more headers.
    pub fn request_with(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<&str>,
        extra: &[(&str, &str)],
    ) -> Reply {
        let mut b = ureq::http::Request::builder()
            .method(method)
            .uri(format!("{}{path}", self.base));
        if let Some(t) = token {
            b = b.header("Authorization", format!("Bearer {t}"));
        }
        for (k, v) in extra {
            b = b.header(*k, *v);
        }
        let response = match body {
            Some(text) => self.agent.run(
                b.header("Content-Type", "application/json")
                    .body(text.to_string())
                    .expect("a request"),
            ),
            None => self.agent.run(b.body(()).expect("a request")),
        };
        let mut response = response.unwrap_or_else(|e| panic!("{method} {path}: {e}"));
        let status = response.status().as_u16();
        let headers = response
            .headers()
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_str().unwrap_or("").to_string()))
            .collect();
        let text = response.body_mut().read_to_string().unwrap_or_default();
        Reply {
            status,
            headers,
            text,
        }
    }

    /// `GET PATH` with a token.
    pub fn get(&self, path: &str, token: &str) -> Reply {
        self.request("GET", path, Some(token), None)
    }

    /// `POST PATH` with a token and a JSON body.
    pub fn post(&self, path: &str, token: &str, body: &Value) -> Reply {
        self.request("POST", path, Some(token), Some(&body.to_string()))
    }

    /// `PUT PATH` with a token and a JSON body.
    pub fn put(&self, path: &str, token: &str, body: &Value) -> Reply {
        self.request("PUT", path, Some(token), Some(&body.to_string()))
    }

    /// `GET PATH` with a token, as a reverse proxy forwards it (`X-Forwarded-For`).
    pub fn get_forwarded(&self, path: &str, token: &str, forwarded_for: &str) -> Reply {
        self.request_with(
            "GET",
            path,
            Some(token),
            None,
            &[("X-Forwarded-For", forwarded_for)],
        )
    }

    /// `DELETE PATH` with a token and a JSON body.
    pub fn delete(&self, path: &str, token: &str, body: &Value) -> Reply {
        self.request("DELETE", path, Some(token), Some(&body.to_string()))
    }

    /// Creates a patient (ward W3-12, 1650 mm, 62 kg) and returns its id.
    pub fn create_patient(&self, token: &str) -> i64 {
        let r = self.post(
            "/api/v1/patients",
            token,
            &json!({"ward_code": "W3-12", "height_mm": 1650, "weight_kg": 62}),
        );
        assert_eq!(r.status, 201, "{}", r.text);
        r.json()["id"].as_i64().expect("the patient's id")
    }

    /// The robot's phase name, from `GET /api/v1/robot/state`.
    pub fn phase(&self, token: &str) -> String {
        let r = self.get("/api/v1/robot/state", token);
        assert_eq!(r.status, 200, "{}", r.text);
        r.json()["phase"]
            .as_str()
            .expect("a phase in the state")
            .to_string()
    }
}

/// Heartbeats the lease every [`HEARTBEAT_EVERY`] over REST until dropped.
pub struct Heartbeat {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Heartbeat {
    /// Starts beating `lease_id` with `token`.
    pub fn start(server: &TestServer, token: &str, lease_id: &str) -> Self {
        let c = Client::new(server);
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let token = token.to_string();
        let body = json!({ "lease_id": lease_id });
        let thread = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                // A busy loop (503) is worth another try on the next beat.
                let r = c.post("/api/v1/robot/heartbeat", &token, &body);
                assert!(r.status == 200 || r.status == 503, "heartbeat: {}", r.text);
                std::thread::sleep(HEARTBEAT_EVERY);
            }
        });
        Self {
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// `GET /api/v1/robot/events` on a raw connection, read as it comes (the stream never ends on
/// its own, so no HTTP client reads it to the end).
pub struct EventStream {
    stream: std::net::TcpStream,
    /// Everything read so far, the response head included.
    pub seen: String,
}

impl EventStream {
    /// Opens the stream with `token`.
    pub fn open(server: &TestServer, token: &str) -> Self {
        use std::io::Write;
        let mut stream = std::net::TcpStream::connect(server.http).expect("the REST port");
        // Short reads, so `read_until` checks its deadline between events.
        stream
            .set_read_timeout(Some(Duration::from_millis(200)))
            .expect("a read timeout");
        write!(
            stream,
            "GET /api/v1/robot/events HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {token}\r\nAccept: text/event-stream\r\n\r\n",
            server.http
        )
        .expect("writing the request");
        Self {
            stream,
            seen: String::new(),
        }
    }

    /// Reads until `done` holds of what was seen, or the stream ends, or `timeout` passes;
    /// returns whether `done` held.
    pub fn read_until(&mut self, timeout: Duration, done: impl Fn(&Self) -> bool) -> bool {
        use std::io::Read;
        let until = std::time::Instant::now() + timeout;
        let mut buf = [0u8; 8192];
        while !done(self) {
            if std::time::Instant::now() >= until {
                return false;
            }
            match self.stream.read(&mut buf) {
                Ok(0) => return done(self),
                Ok(n) => self.seen.push_str(&String::from_utf8_lossy(&buf[..n])),
                Err(_) => {}
            }
        }
        true
    }

    /// The data of the first `kind` event seen, as JSON.
    pub fn first(&self, kind: &str) -> Option<Value> {
        self.seen
            .split(&format!("event: {kind}\n"))
            .nth(1)
            .and_then(|rest| rest.lines().next())
            .and_then(|l| l.strip_prefix("data: "))
            .and_then(|d| serde_json::from_str::<Value>(d).ok())
    }
}

/// The web app's assets, as the page loads them: from its entry points (`app.js`, `app.css`,
/// `icon.svg`) through every module each script imports, each fetched once by `fetch` (given the
/// asset's name under `/assets/`) and checked for a 200, its content type and `nosniff`. Returns
/// each asset's name and answer in the order they were loaded, for a caller's own checks.
pub fn web_app_assets(mut fetch: impl FnMut(&str) -> Reply) -> Vec<(String, Reply)> {
    let mut pending = vec![
        "app.js".to_string(),
        "app.css".to_string(),
        "icon.svg".to_string(),
    ];
    let mut seen: Vec<(String, Reply)> = Vec::new();
    while let Some(name) = pending.pop() {
        if seen.iter().any(|(n, _)| *n == name) {
            continue;
        }
        let r = fetch(&name);
        assert_eq!(r.status, 200, "{name}: {}", r.text);
        let want = match name.rsplit('.').next() {
            Some("js") => "text/javascript; charset=utf-8",
            Some("css") => "text/css; charset=utf-8",
            _ => "image/svg+xml",
        };
        assert_eq!(r.header("content-type"), Some(want), "{name}");
        assert_eq!(
            r.header("x-content-type-options"),
            Some("nosniff"),
            "{name}"
        );
        for import in r.text.split("} from './").skip(1) {
            pending.push(import.split('\'').next().unwrap_or_default().to_string());
        }
        seen.push((name, r));
    }
    seen
}
