//! TLS for both listeners (rustls with the `ring` provider): the certificate and key files, the
//! optional client-certificate authority for gRPC (mTLS), the rule that a non-loopback address is
//! served only over TLS unless the operator says `--insecure-http`, the REST listener that
//! completes handshakes off the accept path, and `nursebot cert self-signed`'s certificate.
//!
//! REST and the web app keep `axum::serve` (the same HTTP stack with and without TLS): a
//! [`TlsListener`] hands it connections whose handshake is done. gRPC uses tonic's own TLS.

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, mpsc};
use tokio_rustls::TlsAcceptor;
use tokio_rustls::server::TlsStream;

/// How long a client may take to complete its TLS handshake before the connection is dropped
/// (ours: a tablet on a ward's Wi-Fi finishes in well under a second; a client that opens a socket
/// and says nothing must not hold a slot).
pub const TLS_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// Handshakes in flight at once on the REST port; further connections wait in the kernel's
/// backlog (ours: the server expects a handful of tablets).
pub const MAX_PENDING_HANDSHAKES: usize = 64;
/// Completed handshakes waiting for the HTTP server to take them (ours).
const ACCEPTED_QUEUE: usize = 16;
/// Pause after a failed `accept` (e.g. out of file descriptors) before trying again, so the loop
/// does not spin (the same figure axum's own listener uses).
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_secs(1);

/// The certificate and key the server presents, and the optional authority gRPC clients'
/// certificates must be signed by.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// PEM certificate chain, the server's certificate first.
    pub cert: PathBuf,
    /// PEM private key (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
    /// PEM certificate(s) of the authority that signs gRPC client certificates; with it, every
    /// gRPC client must present a certificate it signed (mTLS). REST is unaffected.
    pub grpc_client_ca: Option<PathBuf>,
}

/// Why TLS could not be set up, or why an address is refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TlsError {
    /// A certificate or key file could not be read or holds no valid PEM of that kind.
    #[error("{what} file {}: {reason}", path.display())]
    File {
        /// Which file (`--tls-cert`, `--tls-key`, `--grpc-client-ca`).
        what: &'static str,
        /// Its path.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },
    /// rustls refused the pair (e.g. the key does not match the certificate).
    #[error("the certificate and key cannot be used together: {0}")]
    Rustls(#[from] rustls::Error),
    /// A listener would serve tokens and patient data in clear on a network address.
    #[error(
        "refusing to serve {port} on {addr} without TLS: it is not a loopback address, so tokens and \
         patient data would cross the network in clear. Give --tls-cert and --tls-key (a first \
         install can make a pair with `nursebot cert self-signed`), or pass --insecure-http if \
         something else (a reverse proxy on this machine, a VPN) encrypts the traffic"
    )]
    InsecureBind {
        /// `--http` or `--grpc`.
        port: &'static str,
        /// The address.
        addr: SocketAddr,
    },
    /// The self-signed certificate could not be made.
    #[error("making the certificate: {0}")]
    Generate(#[from] rcgen::Error),
}

/// Refuses a non-loopback address without TLS unless `insecure_http` is set.
pub fn check_bind(
    http: SocketAddr,
    grpc: SocketAddr,
    tls: bool,
    insecure_http: bool,
) -> Result<(), TlsError> {
    if tls || insecure_http {
        return Ok(());
    }
    for (port, addr) in [("--http", http), ("--grpc", grpc)] {
        if !addr.ip().is_loopback() {
            return Err(TlsError::InsecureBind { port, addr });
        }
    }
    Ok(())
}

/// rustls's `ring` provider. rustls 0.23.48 deprecated it because `ring` has no post-quantum key
/// exchange; it is still the provider this project builds with, since the alternative
/// (`aws-lc-rs`) needs a C toolchain build (design/stack.md). Classical X25519/P-256 key exchange
/// is what the tablets' browsers negotiate with it.
#[allow(deprecated)]
pub fn ring_provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// Makes rustls use `ring` for any configuration built without naming a provider (tonic's), so a
/// second provider linked in by some dependency can never make that choice ambiguous.
pub fn install_ring_provider() {
    // An error only means a provider is already installed, which is what we want.
    let _ = Arc::unwrap_or_clone(ring_provider()).install_default();
}

fn file_error(what: &'static str, path: &Path, reason: impl std::fmt::Display) -> TlsError {
    TlsError::File {
        what,
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

fn read_file(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|e| file_error(what, path, e))
}

/// The certificates in a PEM file (at least one); errors name the file as `what`.
pub fn certificates(
    what: &'static str,
    path: &Path,
) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let pem = read_file(what, path)?;
    let certs = CertificateDer::pem_slice_iter(&pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| file_error(what, path, e))?;
    if certs.is_empty() {
        return Err(file_error(
            what,
            path,
            "no PEM certificate (-----BEGIN CERTIFICATE-----) in it",
        ));
    }
    Ok(certs)
}

fn private_key(path: &Path) -> Result<PrivateKeyDer<'static>, TlsError> {
    let pem = read_file("--tls-key", path)?;
    PrivateKeyDer::from_pem_slice(&pem).map_err(|e| {
        file_error(
            "--tls-key",
            path,
            format!("no usable PEM private key in it ({e})"),
        )
    })
}

/// TLS ready to serve: the REST acceptor and tonic's configuration, both checked at start.
#[derive(Clone)]
pub struct ServerTls {
    /// The REST and web app acceptor.
    pub rest: TlsAcceptor,
    /// The gRPC configuration.
    pub grpc: tonic::transport::ServerTlsConfig,
    /// Whether gRPC clients must present a certificate.
    pub mtls: bool,
}

impl ServerTls {
    /// Reads and checks the files; every problem names its file.
    pub fn load(files: &TlsFiles) -> Result<Self, TlsError> {
        install_ring_provider();
        let certs = certificates("--tls-cert", &files.cert)?;
        let key = private_key(&files.key)?;
        let mut config = rustls::ServerConfig::builder_with_provider(ring_provider())
            .with_safe_default_protocol_versions()?
            .with_no_client_auth()
            .with_single_cert(certs, key)?;
        // hyper's automatic HTTP/1.1-or-2 server reads what the client picked.
        config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];

        let identity = tonic::transport::Identity::from_pem(
            read_file("--tls-cert", &files.cert)?,
            read_file("--tls-key", &files.key)?,
        );
        let mut grpc = tonic::transport::ServerTlsConfig::new()
            .identity(identity)
            .timeout(TLS_HANDSHAKE_TIMEOUT);
        if let Some(ca) = &files.grpc_client_ca {
            // Parsed here so a bad file is refused at start, naming it, not at the first client.
            certificates("--grpc-client-ca", ca)?;
            grpc = grpc
                .client_ca_root(tonic::transport::Certificate::from_pem(read_file(
                    "--grpc-client-ca",
                    ca,
                )?))
                .client_auth_optional(false);
        }
        Ok(Self {
            rest: TlsAcceptor::from(Arc::new(config)),
            grpc,
            mtls: files.grpc_client_ca.is_some(),
        })
    }
}

/// A listener whose connections have completed their TLS handshake. Handshakes run in their own
/// tasks (at most [`MAX_PENDING_HANDSHAKES`], each bounded by [`TLS_HANDSHAKE_TIMEOUT`]), so a
/// slow or silent client never delays anyone else's connection.
pub struct TlsListener {
    accepted: mpsc::Receiver<(TlsStream<tokio::net::TcpStream>, SocketAddr)>,
    local: SocketAddr,
}

impl TlsListener {
    /// Starts accepting on `listener`; the accept task ends when this listener is dropped.
    pub fn new(listener: TcpListener, acceptor: TlsAcceptor) -> std::io::Result<Self> {
        let local = listener.local_addr()?;
        let (tx, accepted) = mpsc::channel(ACCEPTED_QUEUE);
        tokio::spawn(accept_loop(listener, acceptor, tx));
        Ok(Self { accepted, local })
    }
}

async fn accept_loop(
    listener: TcpListener,
    acceptor: TlsAcceptor,
    tx: mpsc::Sender<(TlsStream<tokio::net::TcpStream>, SocketAddr)>,
) {
    let slots = Arc::new(Semaphore::new(MAX_PENDING_HANDSHAKES));
    loop {
        let permit = tokio::select! {
            () = tx.closed() => return,
            p = slots.clone().acquire_owned() => match p {
                Ok(p) => p,
                Err(_) => return,
            },
        };
        let (tcp, peer) = tokio::select! {
            () = tx.closed() => return,
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!(error = %e, "REST: accept failed");
                    tokio::time::sleep(ACCEPT_ERROR_PAUSE).await;
                    continue;
                }
            },
        };
        let acceptor = acceptor.clone();
        let tx = tx.clone();
        tokio::spawn(async move {
            let _permit = permit;
            match tokio::time::timeout(TLS_HANDSHAKE_TIMEOUT, acceptor.accept(tcp)).await {
                Ok(Ok(tls)) => {
                    let _ = tx.send((tls, peer)).await;
                }
                Ok(Err(e)) => tracing::debug!(%peer, error = %e, "REST: TLS handshake failed"),
                Err(_) => tracing::debug!(%peer, "REST: TLS handshake timed out"),
            }
        });
    }
}

impl axum::serve::Listener for TlsListener {
    type Io = TlsStream<tokio::net::TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.accepted.recv().await {
            Some(conn) => conn,
            // The accept task only ends when this listener is dropped; never resolve otherwise.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.local)
    }
}

/// A self-signed certificate and its key, both PEM, for `hosts` (DNS names or IP addresses).
pub fn self_signed(hosts: &[String]) -> Result<(String, String), TlsError> {
    let pair = rcgen::generate_simple_self_signed(hosts.to_vec())?;
    Ok((pair.cert.pem(), pair.signing_key.serialize_pem()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_without_tls_is_fine_and_network_is_refused() {
        let lo: SocketAddr = "127.0.0.1:8080".parse().unwrap();
        let lo6: SocketAddr = "[::1]:50051".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:50051".parse().unwrap();
        assert!(check_bind(lo, lo6, false, false).is_ok());
        let e = check_bind(lo, any, false, false).unwrap_err();
        assert!(e.to_string().contains("--grpc"), "{e}");
        assert!(e.to_string().contains("--insecure-http"), "{e}");
        assert!(check_bind(any, lo, true, false).is_ok());
        assert!(check_bind(any, any, false, true).is_ok());
    }

    #[test]
    fn a_self_signed_pair_loads_and_a_swapped_key_is_refused() {
        let dir = std::env::temp_dir().join(format!("nursebot-tls-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (cert, key) = self_signed(&["localhost".into(), "127.0.0.1".into()]).unwrap();
        let (_, other_key) = self_signed(&["localhost".into()]).unwrap();
        std::fs::write(dir.join("cert.pem"), &cert).unwrap();
        std::fs::write(dir.join("key.pem"), &key).unwrap();
        std::fs::write(dir.join("other.pem"), &other_key).unwrap();
        let files = TlsFiles {
            cert: dir.join("cert.pem"),
            key: dir.join("key.pem"),
            grpc_client_ca: None,
        };
        assert!(ServerTls::load(&files).is_ok());
        let swapped = TlsFiles {
            key: dir.join("other.pem"),
            ..files.clone()
        };
        assert!(ServerTls::load(&swapped).is_err());
        let key_as_cert = TlsFiles {
            cert: dir.join("key.pem"),
            ..files
        };
        let e = ServerTls::load(&key_as_cert).err().unwrap();
        assert!(e.to_string().starts_with("--tls-cert file"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
