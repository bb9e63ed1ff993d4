//! A small W3C WebDriver client over `ureq`, enough for the browser tests: start `chromedriver`
//! on a free port (killed on drop), open a headless Chromium session, navigate, find elements by
//! CSS, click, type, read text and attributes, run scripts, wait for conditions, and save PNG
//! screenshots. Chromium and chromedriver come from Debian (`chromium`, `chromium-driver`);
//! `CHROME_BIN` and `CHROMEDRIVER` override where they are looked for.
//!
//! Why by hand and not `fantoccini`: the tests need a dozen WebDriver commands, which are plain
//! JSON over HTTP; `ureq` is already here for the REST tests. `fantoccini` would add about twenty
//! crates (its own hyper client stack, `cookie`, `webdriver` types) to a two-core CI build for
//! what these few hundred lines do, and the tests are synchronous, where its API is async.

use base64::Engine as _;
use serde_json::{Value, json};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The W3C key of an element reference in a response.
const ELEMENT_KEY: &str = "element-6066-11e4-a52e-4f735466cecf";
/// The window the tests use: the larger of the two tablet sizes the issue names.
pub const WINDOW: (u32, u32) = (1280, 800);
/// How often a wait polls its condition.
const POLL: Duration = Duration::from_millis(50);

/// What went wrong talking to the driver.
#[derive(Debug)]
pub struct WebDriverError(pub String);

impl std::fmt::Display for WebDriverError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for WebDriverError {}

/// A result of a driver call.
pub type Result<T> = std::result::Result<T, WebDriverError>;

/// Where a binary is: the environment variable if set, else the Debian path; `None` if absent.
fn locate(var: &str, default: &str) -> Option<PathBuf> {
    let path = std::env::var_os(var).map_or_else(|| PathBuf::from(default), PathBuf::from);
    path.is_file().then_some(path)
}

/// The Chromium and chromedriver binaries, or a failure saying how to install them.
pub fn browser_binaries() -> (PathBuf, PathBuf) {
    let chrome = locate("CHROME_BIN", "/usr/bin/chromium");
    let driver = locate("CHROMEDRIVER", "/usr/bin/chromedriver");
    match (chrome, driver) {
        (Some(c), Some(d)) => (c, d),
        (c, d) => panic!(
            "the browser tests need headless Chromium and its driver, and {} missing: run the \
             README's test command, scripts/test, which installs Debian's chromium and \
             chromium-driver when they are missing (or: sudo apt-get install -y chromium \
             chromium-driver), or point CHROME_BIN and CHROMEDRIVER at them",
            match (c.is_none(), d.is_none()) {
                (true, true) => "both are",
                (true, false) => "chromium is",
                _ => "chromedriver is",
            }
        ),
    }
}

/// A running chromedriver, killed on drop.
pub struct Driver {
    child: Child,
    /// `http://127.0.0.1:PORT`.
    pub url: String,
    agent: ureq::Agent,
    log: PathBuf,
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into()
}

impl Driver {
    /// Starts chromedriver on a free loopback port and waits until it is ready.
    pub fn start(driver: &Path, log_dir: &Path) -> Self {
        let port = TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .expect("a free port");
        let log = log_dir.join("chromedriver.log");
        let child = Command::new(driver)
            .arg(format!("--port={port}"))
            .arg(format!("--log-path={}", log.display()))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {}: {e}", driver.display()));
        let d = Self {
            child,
            url: format!("http://127.0.0.1:{port}"),
            agent: agent(),
            log,
        };
        let until = Instant::now() + Duration::from_secs(20);
        loop {
            if let Ok(v) = d.call("GET", "/status", None)
                && v["ready"] == true
            {
                return d;
            }
            assert!(
                Instant::now() < until,
                "chromedriver did not become ready within 20 s; its log: {}",
                std::fs::read_to_string(&d.log).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// One driver call; the response's `value`, or the driver's error.
    fn call(&self, method: &str, path: &str, body: Option<&Value>) -> Result<Value> {
        let url = format!("{}{path}", self.url);
        let response = match (method, body) {
            ("GET", _) => self.agent.get(&url).call(),
            ("DELETE", _) => self.agent.delete(&url).call(),
            (_, Some(b)) => self.agent.post(&url).send_json(b),
            (_, None) => self.agent.post(&url).send_json(json!({})),
        };
        let mut response = response.map_err(|e| WebDriverError(format!("{method} {path}: {e}")))?;
        let status = response.status().as_u16();
        let v: Value = response
            .body_mut()
            .read_json()
            .map_err(|e| WebDriverError(format!("{method} {path}: not JSON: {e}")))?;
        let value = v.get("value").cloned().unwrap_or(Value::Null);
        if status >= 400 {
            return Err(WebDriverError(format!(
                "{method} {path}: {} {}: {}",
                status,
                value["error"].as_str().unwrap_or("error"),
                value["message"]
                    .as_str()
                    .unwrap_or("")
                    .lines()
                    .next()
                    .unwrap_or("")
            )));
        }
        Ok(value)
    }

    /// Opens a headless Chromium session with the tests' window size.
    pub fn session(&self, chrome: &Path) -> Session<'_> {
        self.session_with_args(chrome, &[])
    }

    /// Opens a headless Chromium session with more command-line switches (e.g. a certificate
    /// to trust).
    pub fn session_with_args(&self, chrome: &Path, extra: &[String]) -> Session<'_> {
        let mut args = vec![
            "--headless=new".to_string(),
            "--no-sandbox".to_string(),
            "--disable-gpu".to_string(),
            "--disable-dev-shm-usage".to_string(),
            format!("--window-size={},{}", WINDOW.0, WINDOW.1),
            "--hide-scrollbars".to_string(),
            "--force-device-scale-factor=1".to_string(),
        ];
        args.extend(extra.iter().cloned());
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": chrome.to_string_lossy(), "args": args},
            "goog:loggingPrefs": {"browser": "ALL"},
        }}});
        let v = self
            .call("POST", "/session", Some(&caps))
            .unwrap_or_else(|e| {
                panic!(
                    "a Chromium session: {e}; chromedriver's log: {}",
                    std::fs::read_to_string(&self.log)
                        .unwrap_or_default()
                        .lines()
                        .rev()
                        .take(30)
                        .collect::<Vec<_>>()
                        .join("\n")
                )
            });
        let id = v["sessionId"].as_str().expect("a session id").to_string();
        Session { driver: self, id }
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A found element.
#[derive(Debug, Clone)]
pub struct Element(String);

impl Element {
    /// The element as a script argument (`arguments[i]` in [`Session::execute`]).
    pub fn arg(&self) -> Value {
        json!({ ELEMENT_KEY: self.0 })
    }
}

/// A browser session; closed on drop.
pub struct Session<'a> {
    driver: &'a Driver,
    id: String,
}

impl Session<'_> {
    fn call(&self, method: &str, path: &str, body: Option<Value>) -> Result<Value> {
        self.driver.call(
            method,
            &format!("/session/{}{path}", self.id),
            body.as_ref(),
        )
    }

    /// Navigates to a URL.
    pub fn goto(&self, url: &str) -> Result<()> {
        self.call("POST", "/url", Some(json!({ "url": url })))
            .map(drop)
    }

    /// Sets the window size.
    pub fn resize(&self, width: u32, height: u32) -> Result<()> {
        self.call(
            "POST",
            "/window/rect",
            Some(json!({"width": width, "height": height})),
        )
        .map(drop)
    }

    /// Runs a Chrome DevTools Protocol command (chromedriver's `goog/cdp/execute`).
    pub fn cdp(&self, cmd: &str, params: Value) -> Result<Value> {
        self.call(
            "POST",
            "/goog/cdp/execute",
            Some(json!({"cmd": cmd, "params": params})),
        )
    }

    /// Sets the page's viewport to exactly `width` × `height` CSS pixels at scale 1, as a tablet
    /// of that screen shows it (a window size would include the browser's own frame).
    pub fn set_viewport(&self, width: u32, height: u32) -> Result<()> {
        self.cdp(
            "Emulation.setDeviceMetricsOverride",
            json!({"width": width, "height": height, "deviceScaleFactor": 1, "mobile": false}),
        )
        .map(drop)
    }

    /// Runs the page in a time zone (an IANA name), as a device set to it would.
    pub fn set_time_zone(&self, zone: &str) -> Result<()> {
        self.cdp("Emulation.setTimezoneOverride", json!({"timezoneId": zone}))
            .map(drop)
    }

    /// The first element matching a CSS selector, if any.
    pub fn find(&self, css: &str) -> Result<Option<Element>> {
        let all = self.find_all(css)?;
        Ok(all.into_iter().next())
    }

    /// Every element matching a CSS selector.
    pub fn find_all(&self, css: &str) -> Result<Vec<Element>> {
        let v = self.call(
            "POST",
            "/elements",
            Some(json!({"using": "css selector", "value": css})),
        )?;
        Ok(v.as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|e| e[ELEMENT_KEY].as_str().map(|s| Element(s.to_string())))
                    .collect()
            })
            .unwrap_or_default())
    }

    /// Clicks an element.
    pub fn click(&self, e: &Element) -> Result<()> {
        self.call("POST", &format!("/element/{}/click", e.0), None)
            .map(drop)
    }

    /// Empties an input.
    pub fn clear(&self, e: &Element) -> Result<()> {
        self.call("POST", &format!("/element/{}/clear", e.0), None)
            .map(drop)
    }

    /// Types into an element.
    pub fn send_keys(&self, e: &Element, text: &str) -> Result<()> {
        self.call(
            "POST",
            &format!("/element/{}/value", e.0),
            Some(json!({ "text": text })),
        )
        .map(drop)
    }

    /// An element's rendered text.
    pub fn text(&self, e: &Element) -> Result<String> {
        Ok(self
            .call("GET", &format!("/element/{}/text", e.0), None)?
            .as_str()
            .unwrap_or_default()
            .to_string())
    }

    /// An element's attribute.
    pub fn attribute(&self, e: &Element, name: &str) -> Result<Option<String>> {
        Ok(self
            .call("GET", &format!("/element/{}/attribute/{name}", e.0), None)?
            .as_str()
            .map(str::to_string))
    }

    /// Whether an element is shown.
    pub fn displayed(&self, e: &Element) -> Result<bool> {
        Ok(self
            .call("GET", &format!("/element/{}/displayed", e.0), None)?
            .as_bool()
            .unwrap_or(false))
    }

    /// Whether an element is enabled.
    pub fn enabled(&self, e: &Element) -> Result<bool> {
        Ok(self
            .call("GET", &format!("/element/{}/enabled", e.0), None)?
            .as_bool()
            .unwrap_or(false))
    }

    /// Runs a script in the page (`arguments[i]` are `args`) and returns its value.
    pub fn execute(&self, script: &str, args: Vec<Value>) -> Result<Value> {
        self.call(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": args})),
        )
    }

    /// The short name of the browser's local time zone (`UTC`, `CET`, ...), as the page writes
    /// it beside its times.
    pub fn time_zone_name(&self) -> String {
        self.execute(
            "return new Intl.DateTimeFormat(undefined, {timeZoneName: 'short'}).formatToParts(new Date()).find(p => p.type === 'timeZoneName').value",
            vec![],
        )
        .expect("a script")
        .as_str()
        .expect("a zone name")
        .to_string()
    }

    /// The browser console since the last call (for diagnosing a failure).
    pub fn console(&self) -> String {
        match self.call("POST", "/se/log", Some(json!({"type": "browser"}))) {
            Ok(Value::Array(entries)) => entries
                .iter()
                .map(|e| {
                    format!(
                        "{} {}",
                        e["level"].as_str().unwrap_or(""),
                        e["message"].as_str().unwrap_or("")
                    )
                })
                .collect::<Vec<_>>()
                .join("\n"),
            Ok(_) => String::new(),
            Err(e) => format!("(no console: {e})"),
        }
    }

    /// Polls `f` until it returns `Some`, failing after `timeout` with what the page showed.
    pub fn wait<T>(
        &self,
        timeout: Duration,
        what: &str,
        mut f: impl FnMut(&Self) -> Result<Option<T>>,
    ) -> T {
        let until = Instant::now() + timeout;
        let mut last_error = String::new();
        loop {
            match f(self) {
                Ok(Some(v)) => return v,
                Ok(None) => {}
                // An element replaced while reading it: try again.
                Err(e) => last_error = e.to_string(),
            }
            if Instant::now() >= until {
                let body = self
                    .execute("return document.body.innerText", vec![])
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default();
                panic!(
                    "timed out after {timeout:?} waiting for {what} (last error: {last_error})\n--- the page ---\n{body}\n--- the console ---\n{}",
                    self.console()
                );
            }
            std::thread::sleep(POLL);
        }
    }

    /// Waits for an element matching `css` that is shown, and returns it.
    pub fn wait_for(&self, css: &str, timeout: Duration) -> Element {
        self.wait(timeout, &format!("`{css}` to be shown"), |s| {
            for e in s.find_all(css)? {
                if s.displayed(&e)? {
                    return Ok(Some(e));
                }
            }
            Ok(None)
        })
    }

    /// Waits for an element matching `css` to be in the page, shown or not, and returns it.
    pub fn wait_present(&self, css: &str, timeout: Duration) -> Element {
        self.wait(timeout, &format!("`{css}` to be in the page"), |s| {
            s.find(css)
        })
    }

    /// Waits for an element matching `css` that is shown and enabled, and clicks it.
    pub fn click_when_ready(&self, css: &str, timeout: Duration) {
        self.wait(timeout, &format!("`{css}` to be enabled"), |s| {
            for e in s.find_all(css)? {
                if s.displayed(&e)? && s.enabled(&e)? {
                    s.click(&e)?;
                    return Ok(Some(()));
                }
            }
            Ok(None)
        });
    }

    /// Waits until the text of the element matching `css` contains `needle`; returns the text.
    pub fn wait_text(&self, css: &str, needle: &str, timeout: Duration) -> String {
        self.wait(timeout, &format!("`{css}` to say `{needle}`"), |s| {
            Ok(match s.find(css)? {
                Some(e) => Some(s.text(&e)?).filter(|t| t.contains(needle)),
                None => None,
            })
        })
    }

    /// Saves a screenshot of the window as a PNG file.
    pub fn screenshot(&self, path: &Path) -> Result<()> {
        let v = self.call("GET", "/screenshot", None)?;
        let png = base64::engine::general_purpose::STANDARD
            .decode(v.as_str().unwrap_or_default())
            .map_err(|e| WebDriverError(format!("the screenshot is not base64: {e}")))?;
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| WebDriverError(e.to_string()))?;
        }
        std::fs::write(path, png).map_err(|e| WebDriverError(format!("{}: {e}", path.display())))
    }

    /// Saves the window, once its last frame has painted (the charts redraw on animation
    /// frames), as `name` in [`screenshots_dir`].
    pub fn shot(&self, name: &str) {
        self.execute(
            "return new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r(true))))",
            vec![],
        )
        .ok();
        self.screenshot(&screenshots_dir().join(name))
            .unwrap_or_else(|e| panic!("screenshot {name}: {e}"));
    }

    /// Replaces the text of the field matching `css` (waiting up to `timeout` for it).
    pub fn type_into(&self, css: &str, text: &str, timeout: Duration) {
        let e = self.wait_for(css, timeout);
        self.clear(&e).expect("clear");
        self.send_keys(&e, text).expect("type");
    }

    /// Signs in on the web app's sign-in screen with `token`.
    pub fn sign_in(&self, token: &str, timeout: Duration) {
        self.type_into("#token", token, timeout);
        self.click_when_ready("[data-testid=signin]", timeout);
    }
}

/// Where the browser tests' screenshots go: `target/screenshots/`, or the docs'
/// `docs/screenshots/` with `NURSEBOT_WRITE_DOCS` set (tests never rewrite tracked files unasked).
pub fn screenshots_dir() -> PathBuf {
    if std::env::var_os("NURSEBOT_WRITE_DOCS").is_some() {
        return crate::repo_root().join("docs").join("screenshots");
    }
    // The test executable lives in <target>/<profile>/deps/.
    std::env::current_exe()
        .ok()
        .and_then(|exe| Some(exe.parent()?.parent()?.parent()?.to_path_buf()))
        .unwrap_or_else(|| crate::repo_root().join("target"))
        .join("screenshots")
}

impl Drop for Session<'_> {
    fn drop(&mut self) {
        let _ = self
            .driver
            .call("DELETE", &format!("/session/{}", self.id), None);
    }
}
