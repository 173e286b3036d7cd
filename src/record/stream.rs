//! Opening a recording: a file written by our own sink ([`super::rrd_file`]), optionally a
//! live viewer that can only cost itself ([`super::viewer`]), a batcher whose chunk
//! boundaries do not depend on timing, and the recording's properties.

use super::rrd_file::{Health, RrdWriter, WriteFailure};
use super::viewer::{self, LiveEnd};
use crate::error::{Error, Result};
use rerun::blueprint::Blueprint;
use rerun::external::arrow::array::ArrayRef;
use rerun::external::re_uri::ProxyUri;
use rerun::log::ChunkBatcherConfig;
use rerun::sink::LogSink;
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

/// A write failure of the file `path` as an error naming it.
fn write_err(path: &Path, e: WriteFailure) -> Error {
    match e {
        WriteFailure::Io(source) => Error::Write {
            path: path.to_path_buf(),
            source,
        },
        WriteFailure::Encode(message) => rec_err(path, message),
    }
}

/// Parses a `--connect` URL.
pub fn parse_connect_url(url: &str) -> Result<ProxyUri> {
    url.parse()
        .map_err(|e| Error::Usage(format!("--connect {url}: not a Rerun proxy URL ({e})")))
}

/// Checks that a viewer answers at `url` (bounded waits, see [`viewer::probe`]); `None`
/// with a warning when none does, so that the run writes its file only.
pub fn reachable_viewer(url: &str) -> Result<Option<String>> {
    let uri = parse_connect_url(url)?;
    match viewer::probe(&uri) {
        Ok(()) => Ok(Some(url.to_string())),
        Err(why) => {
            eprintln!(
                "warning: no Rerun viewer answers at {url} ({why}); writing the recording files only (start a viewer with `rerun`)"
            );
            Ok(None)
        }
    }
}

/// A recording being written; complete once [`Recording::finish`] returns.
pub struct Recording {
    pub stream: RecordingStream,
    writer: Option<RrdWriter>,
    health: Health,
    live: Option<LiveEnd>,
    /// Where the bytes go.
    file: PathBuf,
    /// The name the file is known by: its final path, named in errors.
    shown: PathBuf,
    /// Renamed to this by `finish` (recordings opened with [`Recording::create`]).
    rename_to: Option<PathBuf>,
    finished: bool,
}

/// Options for opening a recording.
pub struct OpenOptions<'a> {
    pub recording_id: String,
    /// A viewer to stream to as well (checked by [`reachable_viewer`] first).
    pub connect: Option<&'a str>,
    pub blueprint: Blueprint,
}

impl Recording {
    /// Opens `path` for writing through a hidden temporary file beside it, renamed into
    /// place by [`Recording::finish`].
    pub fn create(path: &Path, opts: OpenOptions<'_>) -> Result<Self> {
        let file_name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "recording.rrd".into());
        let tmp = path.with_file_name(format!(".{file_name}.partial-{}", std::process::id()));
        let mut r = Self::create_at(&tmp, path, opts)?;
        r.rename_to = Some(path.to_path_buf());
        Ok(r)
    }

    /// Opens a recording written at `file` and known as `shown` (the final path of a staged
    /// output, published by its [`crate::output::OutputSet`]).
    pub fn create_at(file: &Path, shown: &Path, opts: OpenOptions<'_>) -> Result<Self> {
        let writer = RrdWriter::create(file).map_err(|e| write_err(shown, e))?;
        let mut sinks: Vec<Box<dyn LogSink>> = vec![Box::new(writer.sink())];
        let mut live = None;
        if let Some(url) = opts.connect {
            let (sink, end) =
                viewer::connect(parse_connect_url(url)?, url).map_err(|e| rec_err(shown, e))?;
            sinks.push(Box::new(sink));
            live = Some(end);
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
            .map_err(|e| rec_err(shown, e))?;
        stream.set_log_time_enabled(false);
        Ok(Self {
            stream,
            health: writer.health(),
            writer: Some(writer),
            live,
            file: file.to_path_buf(),
            shown: shown.to_path_buf(),
            rename_to: None,
            finished: false,
        })
    }

    /// The file's first write error, if writing it failed already: a run stops there
    /// rather than compute steps that cannot be recorded.
    pub fn check(&self) -> Result<()> {
        match self.health.failure() {
            Some(e) => Err(write_err(&self.shown, e)),
            None => Ok(()),
        }
    }

    /// Flushes, ends and checks the file (footer written, synced, every byte on disk) and
    /// renames it into place if it was opened with [`Recording::create`]; gives a live
    /// viewer a bounded time to take the rest. Every clone of the stream must have been
    /// dropped before. Returns the path the recording is known by.
    pub fn finish(mut self) -> Result<PathBuf> {
        let stream = std::mem::replace(&mut self.stream, RecordingStream::disabled());
        let flushed = stream.flush_blocking();
        // A flush fails when the file's writer did: report that, with its cause.
        self.check()?;
        flushed.map_err(|e| rec_err(&self.shown, e))?;
        // Dropping the last handle joins the stream's threads: every message has reached
        // the writer, and the live sink is gone.
        drop(stream);
        if let Some(live) = self.live.take() {
            live.finish();
        }
        let writer = self
            .writer
            .take()
            .ok_or_else(|| rec_err(&self.shown, "finished twice"))?;
        writer.finish().map_err(|e| write_err(&self.shown, e))?;
        if let Some(to) = self.rename_to.take() {
            std::fs::rename(&self.file, &to).map_err(|source| Error::Write {
                path: to.clone(),
                source,
            })?;
        }
        self.finished = true;
        Ok(self.shown.clone())
    }
}

impl Drop for Recording {
    /// An unfinished recording leaves no file behind.
    fn drop(&mut self) {
        let stream = std::mem::replace(&mut self.stream, RecordingStream::disabled());
        drop(stream);
        drop(self.writer.take());
        if !self.finished {
            let _ = std::fs::remove_file(&self.file);
        }
    }
}

/// Stores the experiment's resolved configuration, variant, seed and `record_every` (the
/// cadence of per-step entities, see [`Cadence`]) as properties, and the configuration
/// once more as a static markdown document at [`super::blueprint::CONFIG_ENTITY`], which a
/// text view shows with its line breaks (a property shows it as one line).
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
    )?;
    let markdown = format!(
        "# {experiment}\n\nVariants: {} · seed {seed} · record every {} step(s) · swslam {} (commit {})\n\n```toml\n{}\n```\n",
        variants.join(", "),
        record_every.get(),
        env!("CARGO_PKG_VERSION"),
        env!("SWSLAM_GIT_COMMIT"),
        config_toml.trim_end(),
    );
    rec.log_static(
        super::blueprint::CONFIG_ENTITY.trim_start_matches('/'),
        &rerun::TextDocument::from_markdown(markdown),
    )
}
