//! Opening a recording: a file sink writing to a temporary file renamed into place when the
//! recording is complete, optionally a live viewer, a batcher whose chunk boundaries do not
//! depend on timing, and the recording's properties.

use crate::error::{Error, Result};
use rerun::blueprint::Blueprint;
use rerun::external::arrow::array::ArrayRef;
use rerun::external::re_uri::ProxyUri;
use rerun::log::ChunkBatcherConfig;
use rerun::sink::{FileSink, GrpcSink, LogSink};
use rerun::{AnyValues, RecordingStream, RecordingStreamBuilder};
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The viewer address `--connect` uses by default.
pub const DEFAULT_CONNECT_URL: &str = "rerun+http://127.0.0.1:9876/proxy";

fn rec_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Record {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// True when something accepts TCP connections at the viewer's address. The gRPC sink
/// would otherwise queue forever and stall the file sink beside it.
fn viewer_reachable(uri: &ProxyUri) -> bool {
    use std::net::ToSocketAddrs as _;
    format!("{}:{}", uri.origin.host, uri.origin.port)
        .to_socket_addrs()
        .into_iter()
        .flatten()
        .any(|a| {
            std::net::TcpStream::connect_timeout(&a, std::time::Duration::from_millis(300)).is_ok()
        })
}

/// A recording being written to a temporary file, renamed into place by [`Recording::finish`].
pub struct Recording {
    pub stream: RecordingStream,
    tmp: PathBuf,
    path: PathBuf,
}

/// Options for opening a recording.
pub struct OpenOptions<'a> {
    pub recording_id: String,
    pub connect: Option<&'a str>,
    pub blueprint: Blueprint,
}

impl Recording {
    /// Opens `path` for writing (through a temporary file beside it).
    pub fn create(path: &Path, opts: OpenOptions<'_>) -> Result<Self> {
        let file_name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "recording.rrd".into());
        let tmp = path.with_file_name(format!(".{file_name}.partial-{}", std::process::id()));
        let mut sinks: Vec<Box<dyn LogSink>> =
            vec![Box::new(FileSink::new(&tmp).map_err(|e| rec_err(path, e))?)];
        if let Some(url) = opts.connect {
            let uri: ProxyUri = url.parse().map_err(|e| {
                Error::Usage(format!("--connect {url}: not a Rerun proxy URL ({e})"))
            })?;
            if viewer_reachable(&uri) {
                sinks.push(Box::new(GrpcSink::new(uri)));
            } else {
                eprintln!(
                    "warning: no Rerun viewer listens at {url}; writing {} only (start one with `rerun`)",
                    path.display()
                );
            }
        }
        // No flush by time or size: when those thresholds trip depends on thread timing,
        // which would make chunk boundaries, and so `rrd compare`, differ between runs. The
        // recorder sends its per-step entities as chunks of `FLUSH_EVERY` steps (curves
        // `SERIES_EVERY`) and flushes after each block instead.
        let batcher = ChunkBatcherConfig {
            flush_tick: std::time::Duration::MAX,
            flush_num_bytes: u64::MAX,
            flush_num_rows: u64::MAX,
            chunk_max_rows_if_unsorted: u64::MAX,
            ..ChunkBatcherConfig::DEFAULT
        };
        let stream = RecordingStreamBuilder::new("swslam")
            .recording_id(opts.recording_id)
            .enabled(true)
            .batcher_config(batcher)
            .with_blueprint(opts.blueprint)
            .set_sinks(sinks)
            .map_err(|e| rec_err(path, e))?;
        stream.set_log_time_enabled(false);
        Ok(Self {
            stream,
            tmp,
            path: path.to_path_buf(),
        })
    }

    /// Flushes, closes and renames the file into place. Every clone of the stream must have
    /// been dropped before.
    pub fn finish(mut self) -> Result<PathBuf> {
        let stream = std::mem::replace(&mut self.stream, RecordingStream::disabled());
        stream
            .flush_blocking()
            .map_err(|e| rec_err(&self.path, e))?;
        drop(stream);
        std::fs::rename(&self.tmp, &self.path).map_err(|source| Error::Write {
            path: self.path.clone(),
            source,
        })?;
        Ok(self.path.clone())
    }
}

impl Drop for Recording {
    /// An unfinished recording leaves no file behind.
    fn drop(&mut self) {
        let stream = std::mem::replace(&mut self.stream, RecordingStream::disabled());
        drop(stream);
        if self.tmp.exists() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Stores the experiment's resolved configuration, variant, seed and `record_every` (the
/// cadence of per-step entities, see [`Cadence`]) as properties.
pub fn log_properties(
    rec: &RecordingStream,
    experiment: &str,
    config_toml: &str,
    variants: &[String],
    seed: u64,
    record_every: NonZeroUsize,
) -> rerun::RecordingStreamResult<()> {
    let u64_array =
        |v: u64| Arc::new(rerun::external::arrow::array::UInt64Array::from(vec![v])) as ArrayRef;
    rec.send_recording_name(format!("swslam {experiment}: {}", variants.join(", ")))?;
    rec.send_property(
        "swslam",
        &AnyValues::default()
            .with_component::<rerun::components::Text>("experiment", [experiment])
            .with_component::<rerun::components::Text>(
                "variants",
                variants.iter().map(String::as_str),
            )
            .with_component::<rerun::components::Text>("config", [config_toml])
            .with_component_from_data("seed", u64_array(seed))
            .with_component_from_data("record_every", u64_array(record_every.get() as u64)),
    )
}
