//! TLS end to end, against the real `nursebot serve`: a pair made by `nursebot cert self-signed`
//! serves REST (and the web app's page) and gRPC to clients that trust that certificate, and not
//! to clients that trust another one or speak plain HTTP; with `--grpc-client-ca` a gRPC client
//! must present a certificate that authority signed (mTLS); a network address without TLS is
//! refused unless `--insecure-http` is given; bad certificate files are refused naming the flag.

use nursebot_server::proto::GetStateRequest;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_tests::{SERVE_ON_FREE_PORTS, TestServer, run, self_signed};
use std::ffi::OsString;
use std::path::Path;
use std::time::Duration;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};

/// Longest a call may take.
const CALL_TIMEOUT: Duration = Duration::from_secs(20);

fn tls_args(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Vec<OsString> {
    let mut a: Vec<OsString> = vec![
        "--tls-cert".into(),
        cert.into(),
        "--tls-key".into(),
        key.into(),
    ];
    if let Some(ca) = client_ca {
        a.push("--grpc-client-ca".into());
        a.push(ca.into());
    }
    a
}

/// A REST client that trusts exactly `ca_pem`.
fn agent(ca_pem: &[u8]) -> ureq::Agent {
    use ureq::tls::{Certificate as UCert, RootCerts, TlsConfig, TlsProvider};
    let root = UCert::from_pem(ca_pem).expect("a PEM certificate");
    let tls = TlsConfig::builder()
        .provider(TlsProvider::Rustls)
        .unversioned_rustls_crypto_provider(nursebot_server::tls::ring_provider())
        .root_certs(RootCerts::new_with_certs(&[root]))
        .build();
    ureq::Agent::config_builder()
        .tls_config(tls)
        .http_status_as_error(false)
        .timeout_global(Some(CALL_TIMEOUT))
        .build()
        .into()
}

fn get(agent: &ureq::Agent, url: &str, token: &str) -> Result<(u16, String), ureq::Error> {
    let mut r = agent
        .get(url)
        .header("Authorization", format!("Bearer {token}"))
        .call()?;
    let status = r.status().as_u16();
    Ok((status, r.body_mut().read_to_string().unwrap_or_default()))
}

/// A gRPC channel over TLS trusting `ca_pem`, presenting `identity` if given.
async fn channel(
    server: &TestServer,
    ca_pem: &[u8],
    identity: Option<Identity>,
) -> Result<tonic::transport::Channel, tonic::transport::Error> {
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(ca_pem))
        .domain_name("localhost");
    if let Some(id) = identity {
        tls = tls.identity(id);
    }
    // Connected by address, verified by name (`domain_name`).
    Endpoint::from_shared(format!("https://127.0.0.1:{}", server.grpc.port()))
        .expect("a URL")
        .tls_config(tls)?
        .connect_timeout(Duration::from_secs(5))
        .timeout(CALL_TIMEOUT)
        .connect()
        .await
}

async fn get_state(
    ch: tonic::transport::Channel,
    token: &str,
) -> Result<nursebot_server::proto::RobotState, tonic::Status> {
    let mut req = tonic::Request::new(GetStateRequest {});
    req.metadata_mut().insert(
        "authorization",
        format!("Bearer {token}").parse().expect("ASCII"),
    );
    RobotControlClient::new(ch)
        .get_state(req)
        .await
        .map(|r| r.into_inner())
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a runtime")
}

#[test]
fn rest_the_web_app_and_grpc_are_served_over_tls_to_clients_that_trust_the_certificate() {
    let dir_guard = nursebot_tests::TempDir::new("tls");
    let dir = dir_guard.path().to_path_buf();
    let (cert, key) = self_signed(&dir, "tls");
    let (other_cert, _) = self_signed(&dir, "other");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&key).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "the private key is readable by its owner only");
    }
    let server =
        TestServer::start_with_args(&dir, &dir.join("nursebot.db"), &tls_args(&cert, &key, None));
    let pem = std::fs::read(&cert).unwrap();
    let other_pem = std::fs::read(&other_cert).unwrap();
    // By address, as a tablet given the robot's IP would (the certificate names 127.0.0.1 too).
    let base = format!("https://127.0.0.1:{}", server.http.port());

    // REST and the web app's page, to a client trusting the certificate.
    let trusting = agent(&pem);
    let (status, body) = get(&trusting, &format!("{base}/api/v1/me"), &server.admin_token)
        .expect("an HTTPS request to a trusting client succeeds");
    assert_eq!(status, 200, "{body}");
    assert!(body.contains("admin"), "{body}");
    let (status, page) = get(&trusting, &format!("{base}/"), "").expect("the web app's page");
    assert_eq!(status, 200);
    assert!(page.contains("<html") || page.contains("<!doctype") || page.contains("<!DOCTYPE"));

    // A client trusting another certificate refuses the server; plain HTTP gets no answer.
    let e = get(
        &agent(&other_pem),
        &format!("{base}/api/v1/me"),
        &server.admin_token,
    )
    .expect_err("a client that does not trust the certificate refuses it");
    assert!(
        e.to_string().to_lowercase().contains("certificate")
            || e.to_string().to_lowercase().contains("tls"),
        "{e}"
    );
    let plain: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(CALL_TIMEOUT))
        .build()
        .into();
    assert!(
        plain
            .get(format!("http://127.0.0.1:{}/healthz", server.http.port()))
            .call()
            .is_err(),
        "the TLS port must not answer plain HTTP"
    );

    runtime().block_on(async {
        let ch = channel(&server, &pem, None)
            .await
            .expect("a gRPC TLS connection to a trusting client");
        let state = get_state(ch, &server.admin_token)
            .await
            .expect("GetState over TLS");
        assert!(!state.phase_name.is_empty(), "{state:?}");
        // The token is still required over TLS.
        let ch = channel(&server, &pem, None).await.expect("connects");
        let e = get_state(ch, "not-a-token").await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e}");

        let refused = match channel(&server, &other_pem, None).await {
            Err(_) => true,
            Ok(ch) => get_state(ch, &server.admin_token).await.is_err(),
        };
        assert!(
            refused,
            "a gRPC client trusting another certificate must fail"
        );

        let plain = Endpoint::from_shared(format!("http://127.0.0.1:{}", server.grpc.port()))
            .unwrap()
            .connect_timeout(Duration::from_secs(5))
            .timeout(CALL_TIMEOUT)
            .connect()
            .await;
        let refused = match plain {
            Err(_) => true,
            Ok(ch) => get_state(ch, &server.admin_token).await.is_err(),
        };
        assert!(refused, "the gRPC TLS port must not answer plain gRPC");
    });
}

/// A certificate authority and a client certificate it signed, made with rcgen as an operator
/// would with openssl: (CA PEM, client cert PEM, client key PEM).
fn client_ca_and_cert(name: &str) -> (String, String, String) {
    use rcgen::{
        BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose,
        IsCa, KeyPair, KeyUsagePurpose,
    };
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, format!("{name} client CA"));
    ca.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
    let mut client = CertificateParams::new(vec![format!("{name}-script")]).unwrap();
    client
        .distinguished_name
        .push(DnType::CommonName, format!("{name} script"));
    client.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
    let key = KeyPair::generate().unwrap();
    let cert = client.signed_by(&key, &*ca).unwrap();
    (ca.pem(), cert.pem(), key.serialize_pem())
}

#[test]
fn with_a_client_authority_grpc_accepts_only_clients_with_a_certificate_it_signed() {
    let dir_guard = nursebot_tests::TempDir::new("mtls");
    let dir = dir_guard.path().to_path_buf();
    let (cert, key) = self_signed(&dir, "tls");
    let (ca_pem, client_cert, client_key) = client_ca_and_cert("ward");
    let (_, stranger_cert, stranger_key) = client_ca_and_cert("stranger");
    let ca = dir.join("client-ca.pem");
    std::fs::write(&ca, &ca_pem).unwrap();
    let server = TestServer::start_with_args(
        &dir,
        &dir.join("nursebot.db"),
        &tls_args(&cert, &key, Some(&ca)),
    );
    let pem = std::fs::read(&cert).unwrap();
    runtime().block_on(async {
        let ch = channel(
            &server,
            &pem,
            Some(Identity::from_pem(&client_cert, &client_key)),
        )
        .await
        .expect("a client with a signed certificate connects");
        get_state(ch, &server.admin_token)
            .await
            .expect("and its calls are served");

        for (who, identity) in [
            ("no certificate", None),
            (
                "a certificate from another authority",
                Some(Identity::from_pem(&stranger_cert, &stranger_key)),
            ),
        ] {
            // TLS 1.3 finishes the client's side of the handshake before the server checks the
            // certificate: the refusal shows on the connection or on the first call.
            let refused = match channel(&server, &pem, identity).await {
                Err(_) => true,
                Ok(ch) => get_state(ch, &server.admin_token).await.is_err(),
            };
            assert!(refused, "a gRPC client with {who} must be refused");
        }
    });
    // REST (the tablets' browsers) needs no client certificate.
    let (status, body) = get(
        &agent(&pem),
        &format!("https://127.0.0.1:{}/api/v1/me", server.http.port()),
        &server.admin_token,
    )
    .expect("REST over TLS without a client certificate");
    assert_eq!(status, 200, "{body}");
}

#[test]
fn a_network_address_without_tls_is_refused_unless_insecure_http_is_given() {
    let dir_guard = nursebot_tests::TempDir::new("insecure");
    let dir = dir_guard.path().to_path_buf();
    let db = dir.join("nursebot.db");
    let db_arg = db.to_str().unwrap();
    for (http, grpc, flag) in [
        ("0.0.0.0:0", "127.0.0.1:0", "--http"),
        ("127.0.0.1:0", "0.0.0.0:0", "--grpc"),
    ] {
        let o = run(
            &["serve", "--http", http, "--grpc", grpc, "--db", db_arg],
            "",
        );
        assert_eq!(o.status.code(), Some(2), "refused as bad usage");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(flag), "{err}");
        assert!(err.contains("without TLS"), "{err}");
        assert!(err.contains("--insecure-http"), "{err}");
        assert!(!db.exists(), "nothing is opened before the refusal");
    }
    // With the flag the address is accepted (shown without binding it: tests bind loopback only).
    let o = run(
        &[
            "serve",
            "--http",
            "0.0.0.0:8080",
            "--insecure-http",
            "--print-config",
        ],
        "",
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let printed = String::from_utf8_lossy(&o.stdout);
    assert!(printed.contains("http = \"0.0.0.0:8080\""), "{printed}");
    assert!(printed.contains("insecure_http = true"), "{printed}");
}

#[test]
fn bad_certificate_files_are_refused_naming_the_flag() {
    let dir_guard = nursebot_tests::TempDir::new("badcert");
    let dir = dir_guard.path().to_path_buf();
    let (cert, key) = self_signed(&dir, "tls");
    let (_, other_key) = self_signed(&dir, "other");
    let db = dir.join("nursebot.db");
    let serve = |cert: &Path, key: &Path| {
        let mut args = SERVE_ON_FREE_PORTS.to_vec();
        args.extend([
            db.to_str().unwrap(),
            "--tls-cert",
            cert.to_str().unwrap(),
            "--tls-key",
            key.to_str().unwrap(),
        ]);
        let o = run(&args, "");
        assert_eq!(o.status.code(), Some(2));
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let err = serve(&dir.join("missing.pem"), &key);
    assert!(err.contains("--tls-cert file"), "{err}");
    let err = serve(&key, &key);
    assert!(err.contains("--tls-cert file"), "{err}");
    let err = serve(&cert, &cert);
    assert!(err.contains("--tls-key file"), "{err}");
    let err = serve(&cert, &other_key);
    assert!(err.contains("cannot be used together"), "{err}");
    // A key without its certificate is named too.
    let o = run(
        &[
            "serve",
            "--tls-key",
            key.to_str().unwrap(),
            "--print-config",
        ],
        "",
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("tls_cert (--tls-cert)"));
}
