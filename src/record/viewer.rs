//! The live stream to a running viewer (`--connect`), which can only ever cost itself.
//!
//! The file is the record; the viewer is a convenience. So the viewer never gets to block
//! or fail the run or its file:
//!
//! - [`probe`] checks, with bounded waits, that a Rerun server answers at the address (a
//!   TCP connection within [`CONNECT_TIMEOUT`], then for `rerun+http` the server's HTTP/2
//!   SETTINGS frame within [`ANSWER_TIMEOUT`] of the client preface); when none does, the
//!   run writes its file only.
//! - [`LiveSink`] hands messages to a thread of its own that feeds the SDK's `GrpcSink`,
//!   whose sends and flushes can wait without limit on a server that stopped reading. When
//!   that thread has not taken a message for [`STALL_TIMEOUT`], or the connection is gone,
//!   the live stream is cut (with one warning) and later messages are dropped; its flush
//!   never fails the file's.
//! - At the end, [`LiveEnd::finish`] gives the viewer at most [`FLUSH_TIMEOUT`] to take
//!   what is queued, then lets the thread go.

use rerun::external::crossbeam::channel::{bounded, Receiver, SendTimeoutError, Sender};
use rerun::external::re_uri::{ProxyUri, Scheme};
use rerun::log::LogMsg;
use rerun::sink::{GrpcSink, GrpcSinkConnectionState, LogSink, SinkFlushError};
use std::io::{Read as _, Write as _};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

/// Longest wait for the TCP connection to the viewer.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(1);
/// Longest wait for the viewer's first HTTP/2 frame once connected.
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(2);
/// A viewer that takes no message for this long is cut off.
pub const STALL_TIMEOUT: Duration = Duration::from_secs(5);
/// At the end, the longest wait for the viewer to take the last messages.
pub const FLUSH_TIMEOUT: Duration = Duration::from_secs(5);

/// Messages queued for the viewer's thread.
const QUEUE: usize = 256;

/// The client connection preface of HTTP/2 (RFC 9113, 3.4), then an empty SETTINGS frame.
const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00";
/// The frame type of SETTINGS, which an HTTP/2 server sends first.
const SETTINGS: u8 = 0x4;

/// Checks, with bounded waits, that a Rerun gRPC server answers at `uri`; the error says
/// what was found instead.
pub fn probe(uri: &ProxyUri) -> Result<(), String> {
    // An IPv6 host is written in brackets, which name resolution does not take.
    let host = uri
        .origin
        .host
        .to_string()
        .trim_start_matches('[')
        .trim_end_matches(']')
        .to_string();
    let port = uri.origin.port;
    let tls = uri.origin.scheme == Scheme::RerunHttps;
    let (tx, rx) = bounded(1);
    // Name resolution has no timeout of its own: the whole probe runs on a thread whose
    // answer is awaited for a bounded time.
    let spawned = std::thread::Builder::new()
        .name("viewer_probe".into())
        .spawn(move || {
            let _ = tx.send(answer(&host, port, tls));
        });
    if spawned.is_err() {
        return Err("cannot start the thread that checks for it".into());
    }
    let limit = CONNECT_TIMEOUT + ANSWER_TIMEOUT + Duration::from_secs(2);
    rx.recv_timeout(limit)
        .unwrap_or_else(|_| Err(format!("no answer within {} s", limit.as_secs())))
}

/// Connects to the first address of `host:port` that accepts and, without TLS, reads the
/// server's first HTTP/2 frame.
fn answer(host: &str, port: u16, tls: bool) -> Result<(), String> {
    use std::net::ToSocketAddrs as _;
    let addrs: Vec<_> = (host, port)
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve {host}: {e}"))?
        .collect();
    let mut stream = addrs
        .iter()
        .find_map(|a| std::net::TcpStream::connect_timeout(a, CONNECT_TIMEOUT).ok())
        .ok_or_else(|| "nothing accepts connections there".to_string())?;
    if tls {
        // A TLS handshake is beyond this check; the stream's own limits still apply.
        return Ok(());
    }
    let silent = || {
        format!(
            "it accepted the connection but sent no HTTP/2 frame within {} s",
            ANSWER_TIMEOUT.as_secs()
        )
    };
    stream
        .set_read_timeout(Some(ANSWER_TIMEOUT))
        .and_then(|()| stream.set_write_timeout(Some(ANSWER_TIMEOUT)))
        .and_then(|()| stream.write_all(PREFACE))
        .map_err(|_| silent())?;
    let mut header = [0u8; 9];
    stream.read_exact(&mut header).map_err(|_| silent())?;
    if header[3] == SETTINGS {
        Ok(())
    } else {
        Err("it does not speak HTTP/2 (not a Rerun gRPC server)".into())
    }
}

/// Why and whether the live stream was cut.
struct State {
    url: String,
    cut: AtomicBool,
    reason: Mutex<Option<String>>,
}

impl State {
    fn is_cut(&self) -> bool {
        self.cut.load(Ordering::Acquire)
    }

    /// Cuts the stream; the first cut warns once.
    fn cut(&self, reason: &str) {
        let mut r = self.reason.lock().unwrap_or_else(PoisonError::into_inner);
        if r.is_none() {
            *r = Some(reason.to_string());
            self.cut.store(true, Ordering::Release);
            eprintln!(
                "warning: the live stream to {} stopped ({reason}); the recording file is still written in full",
                self.url
            );
        }
    }
}

/// The stream's end of the live stream.
pub struct LiveSink {
    tx: Sender<LogMsg>,
    state: Arc<State>,
}

/// What the recording keeps of the live stream, to end it.
pub struct LiveEnd {
    state: Arc<State>,
    done: Receiver<()>,
}

/// Starts streaming to the viewer at `uri` (shown as `url` in warnings).
pub fn connect(uri: ProxyUri, url: &str) -> std::io::Result<(LiveSink, LiveEnd)> {
    let state = Arc::new(State {
        url: url.to_string(),
        cut: AtomicBool::new(false),
        reason: Mutex::new(None),
    });
    let (tx, rx) = bounded::<LogMsg>(QUEUE);
    let (done_tx, done) = bounded(1);
    let thread_state = state.clone();
    std::thread::Builder::new()
        .name("live_viewer".into())
        .spawn(move || feed(uri, rx, &thread_state, done_tx))?;
    Ok((
        LiveSink {
            tx,
            state: state.clone(),
        },
        LiveEnd { state, done },
    ))
}

/// The viewer's thread: sends every message to the server until the stream ends or is cut,
/// then flushes with a limit. A client that did not finish is leaked rather than dropped,
/// since dropping it waits for its flush without limit.
fn feed(uri: ProxyUri, rx: Receiver<LogMsg>, state: &State, done: Sender<()>) {
    let grpc = GrpcSink::new(uri);
    for msg in rx.iter() {
        if state.is_cut() {
            continue;
        }
        if let GrpcSinkConnectionState::Disconnected(_) = grpc.status() {
            state.cut("the viewer closed the connection");
            continue;
        }
        grpc.send(msg);
    }
    if !state.is_cut() {
        match grpc.flush_blocking(FLUSH_TIMEOUT) {
            Ok(()) => {
                let _ = done.send(());
                return;
            }
            Err(e) => state.cut(&format!("it did not take the last messages: {e}")),
        }
    }
    std::mem::forget(grpc);
    let _ = done.send(());
}

impl LogSink for LiveSink {
    fn send(&self, msg: LogMsg) {
        if self.state.is_cut() {
            return;
        }
        match self.tx.send_timeout(msg, STALL_TIMEOUT) {
            Ok(()) => {}
            Err(SendTimeoutError::Timeout(_)) => self.state.cut(&format!(
                "the viewer took no data for {} s",
                STALL_TIMEOUT.as_secs()
            )),
            Err(SendTimeoutError::Disconnected(_)) => self.state.cut("its connection ended"),
        }
    }

    /// Never fails: the viewer's state must not fail the file's flush.
    fn flush_blocking(&self, _timeout: Duration) -> Result<(), SinkFlushError> {
        Ok(())
    }
}

impl LiveEnd {
    /// Waits, at most [`FLUSH_TIMEOUT`] and a little, for the viewer to take the last
    /// messages; warns if it did not. The stream must have been dropped before.
    pub fn finish(self) {
        if self.state.is_cut() {
            return;
        }
        if self
            .done
            .recv_timeout(FLUSH_TIMEOUT + Duration::from_secs(1))
            .is_err()
        {
            self.state.cut(&format!(
                "the viewer did not take the last messages within {} s",
                FLUSH_TIMEOUT.as_secs()
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    fn uri(port: u16) -> ProxyUri {
        format!("rerun+http://127.0.0.1:{port}/proxy")
            .parse()
            .unwrap()
    }

    #[test]
    fn a_listener_that_never_answers_is_not_a_viewer() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        // Accepts and holds every connection, answering nothing.
        let held = std::thread::spawn(move || listener.accept().map(|(s, _)| s));
        let err = probe(&uri(port)).unwrap_err();
        assert!(err.contains("sent no HTTP/2 frame"), "{err}");
        drop(held);
    }

    #[test]
    fn a_server_that_sends_settings_passes_and_a_closed_port_fails() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let server = std::thread::spawn(move || {
            let (mut s, _) = listener.accept().unwrap();
            // An empty SETTINGS frame, as an HTTP/2 server sends first.
            s.write_all(&[0, 0, 0, SETTINGS, 0, 0, 0, 0, 0]).unwrap();
            let mut buf = [0u8; 64];
            let _ = s.read(&mut buf);
        });
        assert_eq!(probe(&uri(port)), Ok(()));
        server.join().unwrap();

        let closed = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = closed.local_addr().unwrap().port();
        drop(closed);
        let err = probe(&uri(port)).unwrap_err();
        assert!(err.contains("nothing accepts"), "{err}");
    }
}
