//! The operator web app over HTTPS in a real headless Chromium: the server runs with a pair made
//! by `nursebot cert self-signed`, and the browser trusts exactly that certificate's key (by its
//! SPKI hash, as a tablet would after its certificate was installed; no certificate error is
//! ignored otherwise). A nurse signs in, the page's API calls go over TLS (a secure context),
//! and taking the lease works.

use nursebot_tests::webdriver::{Driver, browser_binaries};
use nursebot_tests::{TempDir, TestServer, run};
use sha2::{Digest, Sha256};
use std::time::Duration;

/// Longest wait for anything the page shows.
const WAIT: Duration = Duration::from_secs(30);

/// Standard base64 with padding (what Chromium's SPKI list takes).
fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::new();
    for chunk in bytes.chunks(3) {
        let n = chunk
            .iter()
            .enumerate()
            .fold(0u32, |n, (i, b)| n | (u32::from(*b) << (16 - 8 * i)));
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(ALPHABET[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

#[test]
fn base64_matches_the_standard_encoding() {
    assert_eq!(base64(b""), "");
    assert_eq!(base64(b"f"), "Zg==");
    assert_eq!(base64(b"fo"), "Zm8=");
    assert_eq!(base64(b"foobar"), "Zm9vYmFy");
}

#[test]
fn the_web_app_works_over_https_with_a_self_signed_certificate() {
    use rcgen::PublicKeyData;
    let (chrome, chromedriver) = browser_binaries();
    let dir_guard = nursebot_tests::TempDir::new("browser-tls");
    let dir = dir_guard.path().to_path_buf();
    let tls = dir.join("tls");
    let o = run(
        &[
            "cert",
            "self-signed",
            "--out",
            tls.to_str().unwrap(),
            "--host",
            "localhost",
        ],
        "",
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let key = std::fs::read_to_string(tls.join("key.pem")).unwrap();
    let spki = rcgen::KeyPair::from_pem(&key)
        .expect("the key file")
        .subject_public_key_info();
    let pin = base64(&Sha256::digest(&spki));
    let server = TestServer::start_with_args(
        &dir,
        &dir.join("nursebot.db"),
        &[
            "--tls-cert".into(),
            tls.join("cert.pem").into(),
            "--tls-key".into(),
            tls.join("key.pem").into(),
        ],
    );
    let nurse = server.token("nurse", "Ward 3 tablet");
    let driver_dir = TempDir::new("chromedriver-tls");
    let driver = Driver::start(&chromedriver, driver_dir.path());
    let s = driver.session_with_args(
        &chrome,
        &[format!("--ignore-certificate-errors-spki-list={pin}")],
    );
    let origin = format!("https://localhost:{}", server.http.port());
    s.goto(&format!("{origin}/")).expect("the page over HTTPS");
    let token = s.wait_for("#token", WAIT);
    let secure = s
        .execute("return [location.protocol, window.isSecureContext]", vec![])
        .expect("a script");
    assert_eq!(secure, serde_json::json!(["https:", true]));
    s.send_keys(&token, &nurse).expect("type the token");
    s.click_when_ready("[data-testid=signin]", WAIT);
    // Signed in: the page read the user, limits and state over HTTPS.
    s.wait_for("[data-testid=add-patient]", WAIT);
    s.click_when_ready("[data-testid=take-lease]", WAIT);
    s.wait_text("[data-testid=lease-status]", "You have control", WAIT);
    let console = s.console();
    assert!(
        !console.contains("ERR_CERT") && !console.contains("Mixed Content"),
        "{console}"
    );
    drop(s);

    // The control: a browser that does not trust the certificate never gets the page.
    let untrusting = driver.session(&chrome);
    let _ = untrusting.goto(&format!("{origin}/"));
    assert!(
        untrusting.find("#token").expect("a find").is_none(),
        "a browser without the certificate must not show the sign-in form"
    );
}
