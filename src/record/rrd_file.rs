//! The `.rrd` file sink: the SDK's encoder on a writer thread, with every write error kept
//! and reported, and the file finished, synced and checked before it counts as written.
//!
//! Why not the SDK's `FileSink`: its writer thread stops at the first write error (a full
//! disk) and leaves the flush requests already queued unanswered, so a flush waits forever;
//! and the footer is written when the sink is dropped, where a failure is only logged, so a
//! truncated file looks finished. Here the writer thread keeps answering after an error,
//! the error reaches the caller, and [`RrdWriter::finish`] returns only once the footer is
//! on disk and the file's size is what was written.

use rerun::external::re_build_info::CrateVersion;
use rerun::external::re_log_encoding::{EncodeError, Encoder, EncodingOptions};
use rerun::log::LogMsg;
use rerun::sink::{LogSink, SinkFlushError};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

/// Messages queued for the writer thread before a sender waits.
const QUEUE: usize = 1024;

/// Why writing the file failed.
#[derive(Debug)]
pub enum WriteFailure {
    /// The operating system refused a write (e.g. no space left on the device).
    Io(std::io::Error),
    /// The encoder failed for another reason.
    Encode(String),
}

impl std::fmt::Display for WriteFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WriteFailure::Io(e) => write!(f, "{e}"),
            WriteFailure::Encode(e) => write!(f, "{e}"),
        }
    }
}

impl From<EncodeError> for WriteFailure {
    fn from(e: EncodeError) -> Self {
        match e {
            EncodeError::Write(io) => WriteFailure::Io(io),
            other => WriteFailure::Encode(other.to_string()),
        }
    }
}

enum Command {
    Message(Box<LogMsg>),
    Flush(SyncSender<Result<(), String>>),
    Finish(SyncSender<Result<u64, WriteFailure>>),
}

/// A failure as it can be shared: the kind of an I/O error (none for an encoding error)
/// and the message.
type SharedFailure = (Option<std::io::ErrorKind>, String);

/// The first failure of a writer, shared with whoever wants to stop early.
#[derive(Debug, Clone, Default)]
pub struct Health(Arc<Mutex<Option<SharedFailure>>>);

impl Health {
    /// The first write error, if any.
    pub fn failure(&self) -> Option<WriteFailure> {
        let first = self
            .0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone();
        first.map(|(kind, message)| match kind {
            Some(kind) => WriteFailure::Io(std::io::Error::new(kind, message)),
            None => WriteFailure::Encode(message),
        })
    }

    fn fail(&self, e: &WriteFailure) {
        let kind = match e {
            WriteFailure::Io(io) => Some(io.kind()),
            WriteFailure::Encode(_) => None,
        };
        self.0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .get_or_insert((kind, e.to_string()));
    }
}

/// A writer thread encoding messages into a file. [`RrdWriter::sink`] gives the stream its
/// end; [`RrdWriter::finish`] ends the file.
pub struct RrdWriter {
    tx: SyncSender<Command>,
    health: Health,
    path: PathBuf,
}

impl RrdWriter {
    /// Creates `path` and starts the thread that writes it.
    pub fn create(path: &Path) -> Result<Self, WriteFailure> {
        let file = std::fs::File::create(path).map_err(WriteFailure::Io)?;
        let counted = Counted {
            inner: std::io::BufWriter::new(file),
            written: 0,
        };
        let encoder = Encoder::new_eager(
            CrateVersion::LOCAL,
            EncodingOptions::PROTOBUF_COMPRESSED,
            counted,
        )?;
        let (tx, rx) = sync_channel(QUEUE);
        let health = Health::default();
        let thread_health = health.clone();
        std::thread::Builder::new()
            .name("rrd_writer".into())
            .spawn(move || write_loop(encoder, rx, thread_health))
            .map_err(WriteFailure::Io)?;
        Ok(Self {
            tx,
            health,
            path: path.to_path_buf(),
        })
    }

    /// The sink a recording stream writes through.
    pub fn sink(&self) -> RrdSink {
        RrdSink {
            tx: self.tx.clone(),
        }
    }

    /// The writer's health, to stop a run at the first write error.
    pub fn health(&self) -> Health {
        self.health.clone()
    }

    /// Writes the footer, flushes, syncs the file and checks that it holds every byte
    /// written; returns its size. Every message must have been sent before (the stream
    /// dropped).
    pub fn finish(self) -> Result<u64, WriteFailure> {
        let (done, result) = sync_channel(1);
        self.tx.send(Command::Finish(done)).map_err(|_| gone())?;
        let written = result.recv().map_err(|_| gone())??;
        let on_disk = std::fs::metadata(&self.path)
            .map_err(WriteFailure::Io)?
            .len();
        if on_disk != written {
            return Err(WriteFailure::Encode(format!(
                "the file holds {on_disk} bytes, {written} were written"
            )));
        }
        Ok(written)
    }
}

fn gone() -> WriteFailure {
    WriteFailure::Encode("the recording's writer thread stopped".into())
}

/// The stream's end of an [`RrdWriter`].
pub struct RrdSink {
    tx: SyncSender<Command>,
}

impl LogSink for RrdSink {
    fn send(&self, msg: LogMsg) {
        // The writer thread never stops reading until it is told to finish, so this waits
        // only while the queue is full; if the thread is gone, its failure is reported by
        // the flush and by `finish`.
        let _ = self.tx.send(Command::Message(Box::new(msg)));
    }

    fn flush_blocking(&self, _timeout: Duration) -> Result<(), SinkFlushError> {
        let (done, result) = sync_channel(1);
        self.tx
            .send(Command::Flush(done))
            .map_err(|_| SinkFlushError::failed(gone().to_string()))?;
        match result.recv() {
            Ok(Ok(())) => Ok(()),
            Ok(Err(message)) => Err(SinkFlushError::failed(message)),
            Err(_) => Err(SinkFlushError::failed(gone().to_string())),
        }
    }
}

/// The writer thread: encodes until told to finish; after a failure it keeps answering
/// (with the failure) and drops further messages, so that no sender ever waits on it.
fn write_loop(mut encoder: Encoder<Counted>, rx: Receiver<Command>, health: Health) {
    let mut failure: Option<WriteFailure> = None;
    let record = |failure: &mut Option<WriteFailure>, e: WriteFailure| {
        health.fail(&e);
        failure.get_or_insert(e);
    };
    while let Ok(command) = rx.recv() {
        match command {
            Command::Message(msg) => {
                if failure.is_none() {
                    if let Err(e) = encoder.append(&msg) {
                        record(&mut failure, e.into());
                    }
                }
            }
            Command::Flush(done) => {
                if failure.is_none() {
                    if let Err(e) = encoder.flush_blocking() {
                        record(&mut failure, e.into());
                    }
                }
                let _ = done.send(match &failure {
                    None => Ok(()),
                    Some(e) => Err(e.to_string()),
                });
            }
            Command::Finish(done) => {
                let result = match failure.take() {
                    Some(e) => {
                        // No footer on a file that failed: it is discarded.
                        let _ = encoder.into_inner();
                        Err(e)
                    }
                    None => finish(encoder),
                };
                let _ = done.send(result);
                return;
            }
        }
    }
    // Every sender is gone without asking to finish: an abandoned file, left without its
    // footer (taking the writer out stops the encoder from writing one when dropped).
    let _ = encoder.into_inner();
}

/// Ends the stream (footer), flushes the buffer and syncs the file; returns the bytes
/// written.
fn finish(mut encoder: Encoder<Counted>) -> Result<u64, WriteFailure> {
    encoder.finish()?;
    encoder.flush_blocking()?;
    let counted = encoder.into_inner()?;
    let written = counted.written;
    let file = counted
        .inner
        .into_inner()
        .map_err(|e| WriteFailure::Io(e.into_error()))?;
    file.sync_all().map_err(WriteFailure::Io)?;
    Ok(written)
}

/// A writer that counts the bytes it accepted.
struct Counted {
    inner: std::io::BufWriter<std::fs::File>,
    written: u64,
}

impl std::io::Write for Counted {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.written += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}
