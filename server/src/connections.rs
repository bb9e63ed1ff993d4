//! Limits on the connections of both listeners, so that nobody on the ward network can use the
//! server up by holding connections open: at most [`MAX_CONNECTIONS_PER_PORT`] at once per port
//! (more wait in the kernel's backlog until one ends), a request head (HTTP/1) or the HTTP/2
//! preface (gRPC) must arrive whole within [`HEADER_READ_TIMEOUT`] (a connection that sends a
//! byte a second, or nothing, is closed), and a connection idle for [`IDLE_TIMEOUT`] is closed.
//!
//! The limits sit in the byte stream ([`Guarded`]), under hyper and tonic, so they hold for any
//! connection a listener hands out, whatever serves it. On the REST port "idle" means no bytes
//! either way and no request waiting for its answer (a long request, or an event stream, which
//! writes at least every 10 s, is not idle); on the gRPC port it means the client sent nothing
//! (the server's keep-alive pings every 10 s, which a live client answers, keep a quiet channel
//! busy).

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};

/// Connections one port serves at once (ours: a ward has a few tablets and scripts; this leaves
/// room for them and for reconnects while bounding the memory and tasks one client can take).
pub const MAX_CONNECTIONS_PER_PORT: usize = 256;
/// Longest a request head (HTTP/1) or the HTTP/2 preface (gRPC) may take to arrive, from the
/// connection's start or the first byte of a request (ours; a tablet sends a head in one packet).
pub const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(10);
/// Longest a connection may stay idle before it is closed (ours; above the event stream's 10 s
/// keep-alive and gRPC's 10 s pings, so live streams and channels never look idle).
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(20);
/// gRPC streams one connection may have open at once (ours; tonic's `max_concurrent_streams`).
pub const MAX_STREAMS_PER_CONNECTION: u32 = 64;
/// The HTTP/2 client preface every HTTP/2 connection starts with (RFC 9113 §3.4).
const H2_PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

/// What a port speaks, which decides what "a request head" and "idle" mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    /// HTTP/1.1 (REST and the web app), or HTTP/2 without TLS if a client opens with its preface.
    Http1,
    /// HTTP/2 only (gRPC).
    Http2,
}

/// A port's limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Connections served at once.
    pub max_connections: usize,
    /// Longest wait for a whole request head or preface.
    pub header_timeout: Duration,
    /// Longest idle time.
    pub idle_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_connections: MAX_CONNECTIONS_PER_PORT,
            header_timeout: HEADER_READ_TIMEOUT,
            idle_timeout: IDLE_TIMEOUT,
        }
    }
}

/// A connection under a port's limits; it holds one of the port's slots while it lives.
#[derive(Debug)]
pub struct Guarded<IO> {
    io: IO,
    _slot: OwnedSemaphorePermit,
    protocol: Protocol,
    limits: Limits,
    timer: Pin<Box<Sleep>>,
    /// When the request head (or preface) under way must be complete; `None` between requests.
    head_due: Option<Instant>,
    /// HTTP/1: a request head was read and its answer not yet written.
    answering: bool,
    /// The last bytes read, to spot a head's end (`\r\n\r\n`) across reads.
    tail: Vec<u8>,
    /// Bytes read so far (to spot the HTTP/2 preface at the start).
    read_total: usize,
    /// The connection speaks HTTP/2 (always on the gRPC port; on the REST port once seen).
    h2: bool,
    last_activity: Instant,
    /// The reader waiting for bytes: woken when an answer is written, so that it arms the idle
    /// timer it could not arm while the answer was pending.
    reader: Option<std::task::Waker>,
}

impl<IO> Guarded<IO> {
    /// `io` under `limits`, holding `slot` until it is dropped. The first request head (or the
    /// preface) is due from now.
    pub fn new(io: IO, slot: OwnedSemaphorePermit, protocol: Protocol, limits: Limits) -> Self {
        let now = Instant::now();
        Self {
            io,
            _slot: slot,
            protocol,
            limits,
            timer: Box::pin(tokio::time::sleep_until(now + limits.header_timeout)),
            head_due: Some(now + limits.header_timeout),
            answering: false,
            tail: Vec::with_capacity(4),
            read_total: 0,
            h2: protocol == Protocol::Http2,
            last_activity: now,
            reader: None,
        }
    }

    /// The connection underneath.
    pub fn get_ref(&self) -> &IO {
        &self.io
    }

    fn on_read(&mut self, bytes: &[u8]) {
        let now = Instant::now();
        self.last_activity = now;
        let start = self.read_total;
        self.read_total += bytes.len();
        if start < H2_PREFACE.len() {
            let n = (H2_PREFACE.len() - start).min(bytes.len());
            let matches = bytes[..n] == H2_PREFACE[start..start + n];
            if self.protocol == Protocol::Http1 && matches && self.read_total >= H2_PREFACE.len() {
                // An HTTP/2 client on the REST port (prior knowledge): its frames have no
                // heads to time; the idle limit still holds.
                self.h2 = true;
            }
            if self.protocol == Protocol::Http2 {
                if self.read_total >= H2_PREFACE.len() {
                    self.head_due = None;
                }
                return;
            }
        }
        if self.h2 {
            self.head_due = None;
            return;
        }
        if self.answering {
            // A body, or the next request pipelined behind this one: its head is timed once
            // this answer is written.
            return;
        }
        if self.head_due.is_none() {
            self.head_due = Some(now + self.limits.header_timeout);
        }
        self.tail.extend_from_slice(bytes);
        if self.tail.windows(4).any(|w| w == b"\r\n\r\n") {
            self.head_due = None;
            self.answering = true;
            self.tail.clear();
        } else {
            let keep = self.tail.len().saturating_sub(3);
            self.tail.drain(..keep);
        }
    }

    fn on_write(&mut self) {
        if self.protocol == Protocol::Http1 {
            self.last_activity = Instant::now();
            if std::mem::take(&mut self.answering)
                && let Some(reader) = self.reader.take()
            {
                reader.wake();
            }
        }
    }

    /// When the connection is next due to be closed, and why.
    fn next_deadline(&self) -> Option<(Instant, &'static str)> {
        let idle = (!self.answering).then(|| {
            (
                self.last_activity + self.limits.idle_timeout,
                "idle for too long",
            )
        });
        let head = self
            .head_due
            .map(|t| (t, "a request head (or preface) did not arrive in time"));
        match (head, idle) {
            (Some(h), Some(i)) => Some(if h.0 <= i.0 { h } else { i }),
            (h, i) => h.or(i),
        }
    }

    /// `Err` once a deadline has passed; otherwise arms the timer to wake the reader at the next.
    fn check(&mut self, cx: &mut Context<'_>) -> io::Result<()> {
        loop {
            let Some((due, why)) = self.next_deadline() else {
                return Ok(());
            };
            if Instant::now() >= due {
                tracing::debug!(why, "closing a connection");
                return Err(io::Error::new(io::ErrorKind::TimedOut, why));
            }
            if self.timer.deadline() != due {
                self.timer.as_mut().reset(due);
            }
            if self.timer.as_mut().poll(cx).is_pending() {
                return Ok(());
            }
        }
    }
}

impl<IO: AsyncRead + Unpin> AsyncRead for Guarded<IO> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        match Pin::new(&mut this.io).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    let filled = buf.filled()[before..].to_vec();
                    this.on_read(&filled);
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => match this.check(cx) {
                Ok(()) => {
                    this.reader = Some(cx.waker().clone());
                    Poll::Pending
                }
                Err(e) => Poll::Ready(Err(e)),
            },
        }
    }
}

impl<IO: AsyncWrite + Unpin> AsyncWrite for Guarded<IO> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let r = Pin::new(&mut this.io).poll_write(cx, buf);
        if let Poll::Ready(Ok(n)) = &r
            && *n > 0
        {
            this.on_write();
        }
        r
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let r = Pin::new(&mut this.io).poll_write_vectored(cx, bufs);
        if let Poll::Ready(Ok(n)) = &r
            && *n > 0
        {
            this.on_write();
        }
        r
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_shutdown(cx)
    }
}

impl<IO: tonic::transport::server::Connected> tonic::transport::server::Connected for Guarded<IO> {
    type ConnectInfo = IO::ConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}

/// A TCP listener whose connections are [`Guarded`]: it waits for a free slot before it
/// accepts, so connections beyond the cap wait in the kernel's backlog.
#[derive(Debug)]
pub struct GuardedListener {
    listener: TcpListener,
    slots: Arc<Semaphore>,
    protocol: Protocol,
    limits: Limits,
}

impl GuardedListener {
    /// `listener` under `limits`.
    pub fn new(listener: TcpListener, protocol: Protocol, limits: Limits) -> Self {
        Self {
            listener,
            slots: Arc::new(Semaphore::new(limits.max_connections)),
            protocol,
            limits,
        }
    }

    /// The next connection, once a slot is free.
    pub async fn next(&mut self) -> (Guarded<TcpStream>, SocketAddr) {
        let slot = match self.slots.clone().acquire_owned().await {
            Ok(slot) => slot,
            // The semaphore is never closed.
            Err(_) => std::future::pending().await,
        };
        loop {
            match self.listener.accept().await {
                Ok((stream, peer)) => {
                    return (Guarded::new(stream, slot, self.protocol, self.limits), peer);
                }
                Err(e) => {
                    // Out of file descriptors and the like: wait rather than spin.
                    tracing::warn!(error = %e, "accepting a connection");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            }
        }
    }

    /// The connections as a stream, for tonic: accepted on a task of their own.
    pub fn into_stream(
        mut self,
        nodelay: bool,
    ) -> tokio_stream::wrappers::ReceiverStream<io::Result<Guarded<TcpStream>>> {
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tokio::spawn(async move {
            loop {
                let (conn, _) = tokio::select! {
                    c = self.next() => c,
                    () = tx.closed() => return,
                };
                if nodelay && let Err(e) = conn.get_ref().set_nodelay(true) {
                    tracing::warn!(error = %e, "a connection: cannot set TCP_NODELAY");
                }
                if tx.send(Ok(conn)).await.is_err() {
                    return;
                }
            }
        });
        tokio_stream::wrappers::ReceiverStream::new(rx)
    }
}

impl axum::serve::Listener for GuardedListener {
    type Io = Guarded<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        self.next().await
    }

    fn local_addr(&self) -> io::Result<SocketAddr> {
        self.listener.local_addr()
    }
}

/// Any axum listener whose connections are [`Guarded`] once accepted (the TLS listener: the
/// limits then read the decrypted stream, where request heads can be seen). It waits for a free
/// slot before it takes the next connection.
pub struct GuardedAfter<L> {
    inner: L,
    slots: Arc<Semaphore>,
    protocol: Protocol,
    limits: Limits,
}

impl<L> GuardedAfter<L> {
    /// `inner`'s connections under `limits`.
    pub fn new(inner: L, protocol: Protocol, limits: Limits) -> Self {
        Self {
            inner,
            slots: Arc::new(Semaphore::new(limits.max_connections)),
            protocol,
            limits,
        }
    }
}

impl<L: axum::serve::Listener> axum::serve::Listener for GuardedAfter<L> {
    type Io = Guarded<L::Io>;
    type Addr = L::Addr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        let slot = match self.slots.clone().acquire_owned().await {
            Ok(slot) => slot,
            // The semaphore is never closed.
            Err(_) => std::future::pending().await,
        };
        let (io, addr) = self.inner.accept().await;
        (Guarded::new(io, slot, self.protocol, self.limits), addr)
    }

    fn local_addr(&self) -> io::Result<Self::Addr> {
        self.inner.local_addr()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// Short limits, so the test sees them act.
    const SHORT: Limits = Limits {
        max_connections: 2,
        header_timeout: Duration::from_millis(300),
        idle_timeout: Duration::from_millis(600),
    };

    async fn serve(limits: Limits) -> SocketAddr {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let app = axum::Router::new().route("/", axum::routing::get(|| async { "ok" }));
        tokio::spawn(async move {
            axum::serve(GuardedListener::new(listener, Protocol::Http1, limits), app)
                .await
                .unwrap();
        });
        addr
    }

    /// Reads until the server closes the connection (or resets it).
    async fn closed(mut s: TcpStream) -> Vec<u8> {
        let mut out = Vec::new();
        let _ = s.read_to_end(&mut out).await;
        out
    }

    async fn get(addr: SocketAddr) -> String {
        let mut s = TcpStream::connect(addr).await.unwrap();
        s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            .await
            .unwrap();
        String::from_utf8_lossy(&closed(s).await).to_string()
    }

    #[tokio::test]
    async fn silent_and_trickling_connections_are_closed_and_others_still_served() {
        let addr = serve(Limits {
            max_connections: 8,
            ..SHORT
        })
        .await;
        let silent = TcpStream::connect(addr).await.unwrap();
        let mut trickle = TcpStream::connect(addr).await.unwrap();
        let trickler = tokio::spawn(async move {
            for b in b"GET / HTTP/1.1\r\nHost: slow\r\n" {
                if trickle.write_all(&[*b]).await.is_err() {
                    return true;
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            // Still open after the whole trickle: the limit did not act.
            false
        });
        assert!(get(addr).await.starts_with("HTTP/1.1 200"));
        assert!(closed(silent).await.is_empty());
        assert!(
            trickler.await.unwrap(),
            "the trickling connection stayed open"
        );
    }

    #[tokio::test]
    async fn an_idle_keep_alive_connection_is_closed_after_its_answer() {
        let addr = serve(SHORT).await;
        let mut s = TcpStream::connect(addr).await.unwrap();
        s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
            .await
            .unwrap();
        let answer = String::from_utf8_lossy(&closed(s).await).to_string();
        assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
        assert!(answer.ends_with("ok"), "{answer}");
    }

    #[tokio::test]
    async fn connections_beyond_the_cap_wait_for_a_slot() {
        let addr = serve(SHORT).await;
        // Both slots taken by connections that send nothing; the third waits in the backlog
        // until the limits close them, and is then served.
        let a = TcpStream::connect(addr).await.unwrap();
        let b = TcpStream::connect(addr).await.unwrap();
        let third = tokio::spawn(get(addr));
        assert!(closed(a).await.is_empty());
        assert!(closed(b).await.is_empty());
        assert!(third.await.unwrap().starts_with("HTTP/1.1 200"));
    }
}
