//! Rerun recordings: snapshots become time-indexed entities, with a blueprint to view them.
//!
//! Entities live under an optional prefix (`/<variant>` in a comparison recording):
//! `world/truth/*`, `world/estimate/*`, `world/window/*`, `world/frontend/tracked`,
//! `world/observations`, `metrics/*` and `log`. Values are true world coordinates; a static
//! transform on `world` mirrors y so that maps display with y pointing up.
//!
//! Recordings are reproducible: a fixed recording id, no wall-clock timeline, and chunk
//! boundaries that do not depend on wall time. Only `metrics/time/*` differs between two
//! runs, and `--no-timing` leaves it out.
//!
//! Logging costs little beside the estimator: the recorder gathers each per-step entity's
//! rows as columns over a block of steps and sends one chunk per entity and block, so
//! there is no log call (and no message to the SDK's batching thread) per entity and step.
//!
//! A covariance that does not exist (a fixed pose, one not computed, the front-end's
//! landmarks) is logged as nothing: the latest pose's `covariance` is then empty, and a
//! window pose's or landmark's entries are nulls in the per-instance `covariance` list.
//! No number stands in for it, so recordings compare equal run to run.
//!
//! Long runs stay viewable with a [`Cadence`] (`--record-every K`): the per-step map and
//! metric entities are logged on every K-th step only, while trajectories keep every pose.

use crate::error::{Error, Result};
use crate::estimator::{Event, Snapshot};
use crate::geometry::Pose2;
use crate::metrics::{RunSummary, StepMetrics};
use crate::runner::Observer;
use crate::sim::Landmark;
use nalgebra::{Matrix2, SymmetricEigen};
use rerun::blueprint::{
    Blueprint, BlueprintActivation, ContainerLike, Grid, Horizontal, Spatial2DView, TextLogView,
    TimePanel, TimeSeriesView, Vertical,
};
use rerun::components::{self, DrawOrder, Position2D, Radius, ShowLabels, Text, Vector2D};
use rerun::datatypes::{Float64, UInt32};
use rerun::external::arrow::array::{ArrayRef, UInt32Array};
use rerun::external::re_uri::ProxyUri;
use rerun::log::{ChunkBatcherConfig, TimeColumn};
use rerun::sink::{FileSink, GrpcSink, LogSink};
use rerun::time::TimeType;
use rerun::{
    AnyValues, Arrows2D, AsComponents, Color, ComponentDescriptor, LineStrips2D, Loggable,
    Points2D, RecordingStream, RecordingStreamBuilder, Scalars, SerializationResult,
    SerializedComponentBatch, SerializedComponentColumn, SeriesLines, TextLog, TextLogLevel,
    Timeline, Transform3D,
};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The viewer address `--connect` uses by default.
pub const DEFAULT_CONNECT_URL: &str = "rerun+http://127.0.0.1:9876/proxy";

/// χ² quantile for 95 % with 2 degrees of freedom: ellipses of `xᵀ P⁻¹ x = 5.991`.
const CHI2_2DOF_95: f64 = 5.991_464_547_107_979;

/// Steps per block: the recorder gathers each entity's rows over a block of this many
/// steps and sends them as one chunk (deterministic chunk boundaries, bounded memory).
const FLUSH_EVERY: usize = 64;

/// Steps per chunk of a metric curve. A curve's rows are a few bytes each, and writing a
/// chunk costs about the same whatever its size, so curves go in longer chunks than the map.
const SERIES_EVERY: usize = 4 * FLUSH_EVERY;

/// Trajectories are split into entities of this many steps, each logged as it grows, so the
/// whole path stays visible while a step never re-logs more than this many points.
const TRAJECTORY_CHUNK: usize = 64;

/// Colours by role.
const TRUTH: [u8; 4] = [90, 90, 90, 255];
const ESTIMATE: [u8; 4] = [30, 120, 230, 255];
const WINDOW: [u8; 4] = [240, 140, 20, 255];
const TRACKED: [u8; 4] = [220, 40, 60, 255];
const OBSERVATION: [u8; 4] = [40, 170, 90, 150];
const COVARIANCE: [u8; 4] = [200, 60, 200, 220];

/// A colour per variant in comparisons.
pub fn variant_color(index: usize) -> Color {
    const PALETTE: [(u8, u8, u8); 8] = [
        (214, 39, 40),
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (23, 190, 207),
    ];
    let (r, g, b) = PALETTE[index % PALETTE.len()];
    Color::from_rgb(r, g, b)
}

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

/// Blueprint of a single-variant recording: the map, the curves and the log.
pub fn variant_blueprint() -> Blueprint {
    let map = Spatial2DView::new("map")
        .with_origin("/")
        .with_contents(["+ /world/**"]);
    let errors = TimeSeriesView::new("error").with_origin("/metrics/error");
    let residual = TimeSeriesView::new("whitened residual norm")
        .with_contents(["+ /metrics/residual/before", "+ /metrics/residual/after"]);
    let chi2 = TimeSeriesView::new("χ² by factor").with_contents([
        "+ /metrics/residual/observation",
        "+ /metrics/residual/prior",
        "+ /metrics/cost",
    ]);
    let time = TimeSeriesView::new("time [ms]").with_origin("/metrics/time");
    let log = TextLogView::new("log").with_origin("/log");
    let side: ContainerLike = Vertical::new([
        errors.into(),
        residual.into(),
        chi2.into(),
        time.into(),
        log.into(),
    ])
    .into();
    Blueprint::new(Horizontal::new([map.into(), side]).with_column_shares(vec![3.0, 2.0]))
        .with_auto_views(false)
        .with_auto_layout(false)
        .with_time_panel(TimePanel::new().with_timeline("step"))
}

/// Blueprint of a comparison: the variants' maps side by side above overlaid curves.
pub fn comparison_blueprint(variants: &[String]) -> Blueprint {
    let maps: Vec<ContainerLike> = variants
        .iter()
        .map(|v| {
            Spatial2DView::new(v.as_str())
                .with_origin(format!("/{v}"))
                .with_contents(["+ $origin/world/**"])
                .into()
        })
        .collect();
    let overlay = |title: &str, path: &str| -> ContainerLike {
        TimeSeriesView::new(title)
            .with_contents(variants.iter().map(|v| format!("+ /{v}/{path}")))
            .into()
    };
    let columns = if variants.len() <= 4 {
        variants.len()
    } else {
        variants.len().div_ceil(2)
    };
    let maps: ContainerLike = Grid::new(maps)
        .with_grid_columns(columns.max(1) as u32)
        .into();
    let curves: ContainerLike = Horizontal::new([
        overlay("position error [m]", "metrics/error/position"),
        overlay("heading error [rad]", "metrics/error/heading"),
        overlay("residual after solve", "metrics/residual/after"),
        overlay("step time [ms]", "metrics/time/step_ms"),
    ])
    .into();
    Blueprint::new(Vertical::new([maps, curves]).with_row_shares(vec![3.0, 1.2]))
        .with_auto_views(false)
        .with_auto_layout(false)
        .with_time_panel(TimePanel::new().with_timeline("step"))
}

/// Re-sends a blueprint to a stream (e.g. after the data, to make it active again).
pub fn send_blueprint(rec: &RecordingStream, bp: Blueprint) -> rerun::RecordingStreamResult<()> {
    bp.send(rec, BlueprintActivation::default())
}

fn xy(p: &nalgebra::Vector2<f64>) -> [f32; 2] {
    [p.x as f32, p.y as f32]
}

fn heading(p: &Pose2, length: f64) -> [f32; 2] {
    [
        (length * p.theta.cos()) as f32,
        (length * p.theta.sin()) as f32,
    ]
}

/// Segments of an ellipse's polyline.
const ELLIPSE_SEGMENTS: usize = 36;

/// `(cos a, sin a)` at the `ELLIPSE_SEGMENTS + 1` angles an ellipse's polyline passes
/// through, computed once.
fn unit_circle() -> &'static [(f64, f64); ELLIPSE_SEGMENTS + 1] {
    static CIRCLE: std::sync::OnceLock<[(f64, f64); ELLIPSE_SEGMENTS + 1]> =
        std::sync::OnceLock::new();
    CIRCLE.get_or_init(|| {
        std::array::from_fn(|k| {
            let a = 2.0 * std::f64::consts::PI * k as f64 / ELLIPSE_SEGMENTS as f64;
            (a.cos(), a.sin())
        })
    })
}

/// The points of the 95 % confidence ellipse of a 2-D Gaussian, closed (the last is the
/// first); none unless the covariance is finite.
fn ellipse_points(
    center: &nalgebra::Vector2<f64>,
    cov: &Matrix2<f64>,
) -> Option<impl Iterator<Item = [f32; 2]>> {
    if cov.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let eig = SymmetricEigen::new(*cov);
    let axes = eig.eigenvalues.map(|l| (CHI2_2DOF_95 * l.max(0.0)).sqrt());
    let center = *center;
    Some(unit_circle().iter().map(move |&(c, s)| {
        let local = nalgebra::Vector2::new(axes[0] * c, axes[1] * s);
        xy(&(center + eig.eigenvectors * local))
    }))
}

/// The 95 % confidence ellipse of a 2-D Gaussian as a closed polyline.
pub fn ellipse(center: &nalgebra::Vector2<f64>, cov: &Matrix2<f64>) -> Option<Vec<[f32; 2]>> {
    ellipse_points(center, cov).map(Iterator::collect)
}

fn u32_array(v: Vec<u32>) -> ArrayRef {
    Arc::new(UInt32Array::from(v))
}

/// A matrix's entries in row-major order.
fn row_major<const R: usize, const C: usize>(
    m: &nalgebra::SMatrix<f64, R, C>,
) -> impl Iterator<Item = f64> + '_ {
    (0..R).flat_map(move |i| (0..C).map(move |j| m[(i, j)]))
}

/// Row-major entries of each instance's `D × D` covariance (`N = D²` entries), nulls for an
/// instance that has none (a fixed pose, a landmark whose covariance was not computed): no
/// number stands in for a covariance that does not exist.
fn covariances<'a, const D: usize, const N: usize>(
    covs: impl Iterator<Item = Option<&'a nalgebra::SMatrix<f64, D, D>>> + 'a,
) -> impl Iterator<Item = Option<Float64>> + 'a {
    const { assert!(N == D * D) };
    covs.flat_map(|c| {
        let mut entries = [None; N];
        if let Some(c) = c {
            for (e, v) in entries.iter_mut().zip(row_major(c)) {
                *e = Some(Float64(v));
            }
        }
        entries
    })
}

/// One component over the rows of a block: every row's values end to end, and how many
/// belong to each row. Serialised once per block, not once per row.
struct Column<T> {
    values: Vec<Option<T>>,
    lengths: Vec<usize>,
}

impl<T> Default for Column<T> {
    fn default() -> Self {
        Self {
            values: Vec::new(),
            lengths: Vec::new(),
        }
    }
}

impl<T: Loggable> Column<T> {
    /// Adds a row of values, `None` for a null.
    fn push_opt(&mut self, row: impl IntoIterator<Item = Option<T>>) {
        let before = self.values.len();
        self.values.extend(row);
        self.lengths.push(self.values.len() - before);
    }

    /// Adds a row of values.
    fn push(&mut self, row: impl IntoIterator<Item = impl Into<T>>) {
        self.push_opt(row.into_iter().map(|v| Some(v.into())));
    }

    /// Adds a row of one value.
    fn one(&mut self, value: impl Into<T>) {
        self.push([value]);
    }

    /// The block's rows as a column of `descriptor`, none if no row has this component;
    /// the column is empty afterwards (and keeps its allocations for the next block).
    fn take(
        &mut self,
        descriptor: ComponentDescriptor,
    ) -> SerializationResult<Option<SerializedComponentColumn>> {
        if self.lengths.is_empty() {
            return Ok(None);
        }
        let array = T::to_arrow_opt(self.values.iter().map(|v| v.as_ref().map(Cow::Borrowed)));
        self.values.clear();
        let lengths = self.lengths.drain(..);
        SerializedComponentBatch::new(array?, descriptor)
            .partitioned(lengths)
            .map(Some)
    }
}

/// The components of one kind of entity, as columns over a block.
trait Components: Default {
    /// Every component some row has, as columns; the components are empty afterwards.
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>>;
}

/// The taken columns that exist.
fn present(
    columns: impl IntoIterator<Item = SerializationResult<Option<SerializedComponentColumn>>>,
) -> SerializationResult<Vec<SerializedComponentColumn>> {
    columns
        .into_iter()
        .filter_map(std::result::Result::transpose)
        .collect()
}

/// Arrows (poses) per row and their numbers (`steps`, `pose`, `covariance`).
#[derive(Default)]
struct Arrows {
    vectors: Column<Vector2D>,
    origins: Column<Position2D>,
    colors: Column<Color>,
    radii: Column<Radius>,
    steps: Column<UInt32>,
    pose: Column<Float64>,
    covariance: Column<Float64>,
}

impl Arrows {
    /// A row of arrows `length` long along the headings of `poses`.
    fn poses<'a>(
        &mut self,
        poses: impl Iterator<Item = &'a Pose2> + Clone,
        length: f64,
        color: [u8; 4],
        radius: f32,
    ) {
        self.vectors.push(poses.clone().map(|p| heading(p, length)));
        self.origins.push(poses.map(|p| xy(&p.translation())));
        self.colors.one(color);
        self.radii.one(radius);
    }
}

impl Components for Arrows {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([
            self.vectors.take(Arrows2D::descriptor_vectors()),
            self.origins.take(Arrows2D::descriptor_origins()),
            self.colors.take(Arrows2D::descriptor_colors()),
            self.radii.take(Arrows2D::descriptor_radii()),
            self.steps.take(ComponentDescriptor::partial("steps")),
            self.pose.take(ComponentDescriptor::partial("pose")),
            self.covariance
                .take(ComponentDescriptor::partial("covariance")),
        ])
    }
}

/// Labelled points per row and their numbers (`ids`, `covariance`).
#[derive(Default)]
struct Points {
    positions: Column<Position2D>,
    colors: Column<Color>,
    radii: Column<Radius>,
    labels: Column<Text>,
    show_labels: Column<ShowLabels>,
    draw_order: Column<DrawOrder>,
    ids: Column<UInt32>,
    covariance: Column<Float64>,
}

impl Points {
    /// A row of points labelled by ID.
    fn labelled<'a>(
        &mut self,
        points: impl Iterator<Item = (u32, &'a nalgebra::Vector2<f64>)> + Clone,
        color: [u8; 4],
        radius: f32,
        show_labels: bool,
    ) {
        self.positions.push(points.clone().map(|(_, p)| xy(p)));
        self.labels
            .push(points.clone().map(|(id, _)| id.to_string()));
        self.ids.push(points.map(|(id, _)| id));
        self.colors.one(color);
        self.radii.one(radius);
        self.show_labels.one(show_labels);
    }
}

impl Components for Points {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([
            self.positions.take(Points2D::descriptor_positions()),
            self.radii.take(Points2D::descriptor_radii()),
            self.colors.take(Points2D::descriptor_colors()),
            self.labels.take(Points2D::descriptor_labels()),
            self.show_labels.take(Points2D::descriptor_show_labels()),
            self.draw_order.take(Points2D::descriptor_draw_order()),
            self.ids.take(ComponentDescriptor::partial("ids")),
            self.covariance
                .take(ComponentDescriptor::partial("covariance")),
        ])
    }
}

/// Line strips over the rows of a block, their points end to end: like a
/// `Column<LineStrip2D>` without a vector per strip.
#[derive(Default)]
struct StripColumn {
    /// x, y of every point.
    coordinates: Vec<f32>,
    /// Points per strip.
    points: Vec<usize>,
    /// Strips per row.
    lengths: Vec<usize>,
}

impl StripColumn {
    /// Adds a row of strips.
    fn push<S: IntoIterator<Item = [f32; 2]>>(&mut self, strips: impl IntoIterator<Item = S>) {
        let before = self.points.len();
        for strip in strips {
            let start = self.coordinates.len();
            self.coordinates.extend(strip.into_iter().flatten());
            self.points.push((self.coordinates.len() - start) / 2);
        }
        self.lengths.push(self.points.len() - before);
    }

    /// The block's rows as a column of `descriptor`, as [`Column::take`] does.
    fn take(
        &mut self,
        descriptor: ComponentDescriptor,
    ) -> SerializationResult<Option<SerializedComponentColumn>> {
        use rerun::external::arrow::array::{FixedSizeListArray, Float32Array, ListArray};
        use rerun::external::arrow::buffer::OffsetBuffer;
        use rerun::external::arrow::datatypes::{DataType, Field};
        if self.lengths.is_empty() {
            return Ok(None);
        }
        // The layout `LineStrip2D` serialises to: a list of `Vec2D` (two f32) per strip.
        let coordinates = Float32Array::from(std::mem::take(&mut self.coordinates));
        let offsets = OffsetBuffer::from_lengths(self.points.drain(..));
        let lengths = self.lengths.drain(..);
        let points = FixedSizeListArray::try_new(
            Arc::new(Field::new("item", DataType::Float32, false)),
            2,
            Arc::new(coordinates),
            None,
        )?;
        let strips = ListArray::try_new(
            Arc::new(Field::new(
                "item",
                rerun::datatypes::Vec2D::arrow_datatype(),
                false,
            )),
            offsets,
            Arc::new(points),
            None,
        )?;
        SerializedComponentBatch::new(Arc::new(strips), descriptor)
            .partitioned(lengths)
            .map(Some)
    }
}

/// Line strips per row (ellipses, observation rays, a trajectory chunk) and their `ids`.
#[derive(Default)]
struct Strips {
    strips: StripColumn,
    colors: Column<Color>,
    radii: Column<Radius>,
    ids: Column<UInt32>,
}

impl Strips {
    fn row<S: IntoIterator<Item = [f32; 2]>>(
        &mut self,
        strips: impl IntoIterator<Item = S>,
        color: [u8; 4],
        radius: f32,
    ) {
        self.strips.push(strips);
        self.colors.one(color);
        self.radii.one(radius);
    }
}

impl Components for Strips {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([
            self.strips.take(LineStrips2D::descriptor_strips()),
            self.radii.take(LineStrips2D::descriptor_radii()),
            self.colors.take(LineStrips2D::descriptor_colors()),
            self.ids.take(ComponentDescriptor::partial("ids")),
        ])
    }
}

/// One scalar per row.
#[derive(Default)]
struct Series {
    scalars: Column<components::Scalar>,
}

impl Components for Series {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([self.scalars.take(Scalars::descriptor_scalars())])
    }
}

/// Log lines.
#[derive(Default)]
struct Lines {
    text: Column<Text>,
    level: Column<components::TextLogLevel>,
}

impl Components for Lines {
    fn take(&mut self) -> SerializationResult<Vec<SerializedComponentColumn>> {
        present([
            self.text.take(TextLog::descriptor_text()),
            self.level.take(TextLog::descriptor_level()),
        ])
    }
}

/// A row's place on the `step` and `time` timelines.
#[derive(Debug, Clone, Copy)]
struct Time {
    step: i64,
    /// Simulated time in nanoseconds.
    nanos: i64,
}

impl Time {
    fn of(s: &Snapshot) -> Self {
        let nanos = std::time::Duration::try_from_secs_f64(s.time.max(0.0))
            .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX));
        Self {
            step: s.step as i64,
            nanos,
        }
    }

    fn set(&self, rec: &RecordingStream) {
        rec.set_time_sequence("step", self.step);
        rec.set_time("time", std::time::Duration::from_nanos(self.nanos as u64));
    }
}

/// One entity's rows over the current block of steps: their times and components.
#[derive(Default)]
struct Entity<C> {
    steps: Vec<i64>,
    nanos: Vec<i64>,
    components: C,
}

/// A chunk to send: the entity path below the target's prefix, the rows' times, the
/// components.
type BlockChunk = (String, [TimeColumn; 2], Vec<SerializedComponentColumn>);

impl<C: Components> Entity<C> {
    /// Starts a row at `t`; the caller adds one row to each component this entity has.
    fn row(&mut self, t: Time) -> &mut C {
        self.steps.push(t.step);
        self.nanos.push(t.nanos);
        &mut self.components
    }

    /// The block's rows as a chunk of `path`, none if there are none.
    fn take(&mut self, path: String) -> SerializationResult<Option<BlockChunk>> {
        if self.steps.is_empty() {
            return Ok(None);
        }
        let times = [
            TimeColumn::new_sequence("step", self.steps.drain(..)),
            TimeColumn::new(
                None,
                Timeline::new("time", TimeType::DurationNs),
                self.nanos.drain(..).collect(),
            ),
        ];
        Ok(Some((path, times, self.components.take()?)))
    }
}

/// What the recorder logs per step, gathered over a block of [`FLUSH_EVERY`] steps and sent
/// as one chunk per entity: a log call per entity and step (a message to the SDK's batching
/// thread, a serialisation per row) costs more than the data.
#[derive(Default)]
struct Block {
    truth_pose: Entity<Arrows>,
    estimate_pose: Entity<Arrows>,
    window_poses: Entity<Arrows>,
    pose_covariance: Entity<Strips>,
    window_landmarks: Entity<Points>,
    landmark_covariance: Entity<Strips>,
    tracked: Entity<Points>,
    observations: Entity<Strips>,
    /// `metrics/<path>` by path.
    metrics: BTreeMap<&'static str, Entity<Series>>,
    /// `world/<name>/trajectory/<chunk>` by name and chunk.
    trajectories: BTreeMap<(&'static str, usize), Entity<Strips>>,
    log: Entity<Lines>,
}

impl Block {
    /// The map entities of one step (trajectories are added by [`Recorder::log_step`]).
    /// Sizes (radii, arrow lengths) are in metres times `scale`, the scene's size.
    fn world(&mut self, t: Time, s: &Snapshot, scale: f64) {
        let r = |radius: f32| radius * scale as f32;
        if let Some(truth) = &s.truth {
            self.truth_pose
                .row(t)
                .poses(std::iter::once(truth), 0.6 * scale, TRUTH, r(0.04));
        }
        let est = &s.estimate;
        let row = self.estimate_pose.row(t);
        row.poses(std::iter::once(est), 0.6 * scale, ESTIMATE, r(0.05));
        row.pose.push([est.x, est.y, est.theta]);
        // Empty when there is none.
        row.covariance.push(s.covariance.iter().flat_map(row_major));

        // Window poses with their covariances (row-major 3x3 each).
        let wp = &s.window_poses;
        let row = self.window_poses.row(t);
        row.poses(wp.iter().map(|e| &e.pose), 0.35 * scale, WINDOW, r(0.025));
        row.steps.push(wp.iter().map(|e| e.step as u32));
        row.covariance.push_opt(covariances::<3, 9>(
            wp.iter().map(|e| e.covariance.as_ref()),
        ));
        self.pose_covariance.row(t).row(
            wp.iter().filter_map(|e| {
                let c = e.covariance?.fixed_view::<2, 2>(0, 0).into_owned();
                ellipse_points(&e.pose.translation(), &c)
            }),
            COVARIANCE,
            r(0.012),
        );

        let wl = &s.window_landmarks;
        let row = self.window_landmarks.row(t);
        row.labelled(
            wl.iter().map(|l| (l.id, &l.position)),
            WINDOW,
            r(0.08),
            false,
        );
        row.covariance.push_opt(covariances::<2, 4>(
            wl.iter().map(|l| l.covariance.as_ref()),
        ));
        self.landmark_covariance.row(t).row(
            wl.iter()
                .filter_map(|l| ellipse_points(&l.position, l.covariance.as_ref()?)),
            COVARIANCE,
            r(0.01),
        );

        let row = self.tracked.row(t);
        row.labelled(
            s.tracked.iter().map(|(id, l)| (*id, l)),
            TRACKED,
            r(0.14),
            true,
        );
        row.draw_order.one(25.0f32);

        let origin = xy(&est.translation());
        let row = self.observations.row(t);
        row.row(
            s.observations
                .iter()
                .map(|o| [origin, xy(&s.sensor.landmark(est, &o.z))]),
            OBSERVATION,
            r(0.008),
        );
        row.ids.push(s.observations.iter().map(|o| o.id));
    }

    /// The curves of one step.
    fn metrics(&mut self, t: Time, s: &Snapshot, m: &StepMetrics, timing: bool) {
        use crate::backend::factors::FactorKind;
        let mut scalar = |path: &'static str, v: f64| {
            self.metrics.entry(path).or_default().row(t).scalars.one(v);
        };
        if let Some(e) = m.position_error {
            scalar("error/position", e);
        }
        if let Some(e) = m.heading_error {
            scalar("error/heading", e);
        }
        if let Some(n) = m.pose_nees {
            scalar("nees/pose", n);
        }
        if let Some(n) = m.landmark_nees {
            scalar("nees/landmarks", n);
        }
        if let Some(r) = s.backend.as_ref().or(s.frontend.as_ref()) {
            scalar("residual/before", r.chi2_before.sqrt());
            scalar("residual/after", r.chi2_after.sqrt());
            let kind = |k| r.chi2_by_kind.get(&k).copied().unwrap_or(0.0);
            scalar("residual/observation", kind(FactorKind::Observation));
            scalar(
                "residual/prior",
                kind(FactorKind::Prior) + kind(FactorKind::Gauge),
            );
            scalar("cost", r.chi2_after);
            scalar("iterations", r.iterations as f64);
        }
        scalar("window/poses", s.window_poses.len() as f64);
        scalar("window/landmarks", s.window_landmarks.len() as f64);
        if timing {
            scalar("time/step_ms", s.timing.step_ms());
            scalar("time/frontend_ms", s.timing.frontend_ms);
            scalar("time/backend_ms", s.timing.backend_ms);
            scalar("time/covariance_ms", s.timing.covariance_ms);
        }
    }

    /// The log lines of one step's events.
    fn events(&mut self, t: Time, s: &Snapshot) {
        for e in &s.events {
            let (text, level) = match e {
                Event::TrackingLost { tracked } => (
                    format!(
                        "step {}: tracking lost ({tracked} usable landmarks); kept the prediction",
                        s.step
                    ),
                    TextLogLevel::WARN,
                ),
                Event::Marginalized(r) => (
                    format!(
                        "step {}: marginalised pose {} and {} landmarks {:?}; prior now spans {} dims",
                        s.step,
                        r.pose,
                        r.landmarks.len(),
                        r.landmarks,
                        r.prior_dim
                    ),
                    TextLogLevel::DEBUG,
                ),
                Event::Dropped(r) => (
                    format!(
                        "step {}: dropped pose {} and {} landmarks {:?} without a prior",
                        s.step,
                        r.pose,
                        r.landmarks.len(),
                        r.landmarks
                    ),
                    TextLogLevel::DEBUG,
                ),
                Event::SolveFailed { stage, reason } => (
                    format!("step {}: {stage} LM failed: {reason}", s.step),
                    TextLogLevel::ERROR,
                ),
            };
            let row = self.log.row(t);
            row.text.one(text);
            row.level.one(level);
        }
    }

    /// Every entity's rows as chunks, in a fixed order, the metric curves' only if `series`;
    /// what is taken is empty afterwards.
    fn take(&mut self, series: bool) -> SerializationResult<Vec<BlockChunk>> {
        let fixed = [
            self.truth_pose.take("world/truth/pose".into()),
            self.estimate_pose.take("world/estimate/pose".into()),
            self.window_poses.take("world/window/poses".into()),
            self.pose_covariance
                .take("world/window/pose_covariance".into()),
            self.window_landmarks.take("world/window/landmarks".into()),
            self.landmark_covariance
                .take("world/window/landmark_covariance".into()),
            self.tracked.take("world/frontend/tracked".into()),
            self.observations.take("world/observations".into()),
            self.log.take("log".into()),
        ];
        let metrics = self
            .metrics
            .iter_mut()
            .filter(|_| series)
            .map(|(path, e)| e.take(format!("metrics/{path}")));
        let trajectories = std::mem::take(&mut self.trajectories)
            .into_iter()
            .map(|((name, chunk), mut e)| e.take(format!("world/{name}/trajectory/{chunk:05}")));
        fixed
            .into_iter()
            .chain(metrics)
            .chain(trajectories)
            .filter_map(std::result::Result::transpose)
            .collect()
    }
}

/// Growing trajectory split into chunks of [`TRAJECTORY_CHUNK`] steps. Every pose is
/// added; the recorder logs a chunk only on some steps, so the chunk remembers whether it
/// holds points not logged yet.
#[derive(Default)]
struct Path2 {
    points: Vec<[f32; 2]>,
    chunk: usize,
    unlogged: bool,
}

/// A trajectory chunk to log: its index and its points.
type PathChunk = (usize, Vec<[f32; 2]>);

impl Path2 {
    /// Adds a point. Each chunk starts with the last point of the previous one, so that
    /// chunks join. Returns the previous chunk, complete, if this point starts a new chunk
    /// while the previous one has points not logged yet.
    fn push(&mut self, step: usize, p: [f32; 2]) -> Option<PathChunk> {
        let chunk = step / TRAJECTORY_CHUNK;
        let mut finished = None;
        if chunk != self.chunk {
            if self.unlogged {
                finished = Some((self.chunk, self.points.clone()));
            }
            let last = self.points.last().copied();
            self.points.clear();
            self.points.extend(last);
            self.chunk = chunk;
        }
        self.points.push(p);
        self.unlogged = true;
        finished
    }

    /// The current chunk if it has points not logged yet; they count as logged from now on.
    fn take_unlogged(&mut self) -> Option<PathChunk> {
        std::mem::take(&mut self.unlogged).then(|| (self.chunk, self.points.clone()))
    }
}

/// Which steps the recorder logs in full: every `every`-th step (by step index) and the
/// last one. Trajectories, the final trajectory, the summary and static data are logged
/// regardless, so a thinned recording stays complete where it matters and small where
/// it repeats itself.
#[derive(Debug, Clone, Copy)]
pub struct Cadence {
    every: NonZeroUsize,
    steps: usize,
}

impl Cadence {
    /// Every `every`-th step of a run of `steps` steps, and its last.
    pub fn new(every: NonZeroUsize, steps: usize) -> Self {
        Self { every, steps }
    }

    /// True when `step` is logged in full.
    pub fn records(&self, step: usize) -> bool {
        step.is_multiple_of(self.every.get()) || step + 1 >= self.steps
    }
}

/// Where one run's snapshots go: a stream and the entity prefix within it.
pub struct Target {
    pub stream: RecordingStream,
    /// `""` or `"<variant>/"`.
    pub prefix: String,
    /// Series name and colour in comparisons.
    pub series: Option<(String, Color)>,
}

/// The marker scale of a scene with these landmarks: 1 up to 25 m across, then growing
/// with the extent.
fn scene_scale(landmarks: &[Landmark]) -> f64 {
    let (mut lo, mut hi) = (
        nalgebra::Vector2::repeat(f64::INFINITY),
        nalgebra::Vector2::repeat(f64::NEG_INFINITY),
    );
    for l in landmarks {
        lo = lo.inf(&l.position);
        hi = hi.sup(&l.position);
    }
    let extent = (hi - lo).max();
    if extent.is_finite() {
        (extent / 25.0).max(1.0)
    } else {
        1.0
    }
}

/// Logs snapshots of one run to one or more targets.
pub struct Recorder {
    targets: Vec<Target>,
    timing: bool,
    cadence: Cadence,
    truth_path: Path2,
    estimate_path: Path2,
    /// The per-step entities of the steps since the last block was sent.
    block: Block,
    /// Size of the scene: markers and lines are drawn this many times their size in a
    /// world of about 25 m, so that a 300 m park is as legible as the reference grid.
    scale: f64,
    /// The last step logged: where the final trajectory and the summary go.
    last: Option<Time>,
    pub errors: Vec<String>,
}

impl Recorder {
    /// A recorder logging to `targets`, with wall-clock timings if `timing`, in full on the
    /// steps `cadence` selects.
    pub fn new(targets: Vec<Target>, timing: bool, cadence: Cadence) -> Self {
        Self {
            targets,
            timing,
            cadence,
            truth_path: Path2::default(),
            estimate_path: Path2::default(),
            block: Block::default(),
            scale: 1.0,
            last: None,
            errors: Vec::new(),
        }
    }

    fn each(&mut self, f: impl Fn(&RecordingStream, &str) -> rerun::RecordingStreamResult<()>) {
        for t in &self.targets {
            if let Err(e) = f(&t.stream, &t.prefix) {
                self.errors.push(e.to_string());
            }
        }
    }

    /// Static content: the y-up transform, true landmarks and series styles.
    pub fn log_static(&mut self, landmarks: &[Landmark]) {
        self.scale = scene_scale(landmarks);
        let pts = Points2D::new(landmarks.iter().map(|l| xy(&l.position)))
            .with_radii([0.06 * self.scale as f32])
            .with_colors([TRUTH])
            .with_labels(landmarks.iter().map(|l| l.id.to_string()))
            .with_show_labels(false);
        let series: Vec<(usize, Option<(String, Color)>)> = self
            .targets
            .iter()
            .map(|t| t.series.clone())
            .enumerate()
            .collect();
        self.each(|rec, p| {
            rec.log_static(
                format!("{p}world"),
                &Transform3D::from_scale([1.0f32, -1.0, 1.0]),
            )?;
            rec.log_static(format!("{p}world/truth/landmarks"), &pts)
        });
        for (i, s) in series {
            let t = &self.targets[i];
            let styled = |name: &str| match &s {
                Some((variant, color)) => SeriesLines::new()
                    .with_names([variant.as_str()])
                    .with_colors([*color]),
                None => SeriesLines::new().with_names([name]),
            };
            let mut result = Ok(());
            for (path, name) in [
                ("metrics/error/position", "position error [m]"),
                ("metrics/error/heading", "heading error [rad]"),
                ("metrics/residual/before", "‖r‖ before"),
                ("metrics/residual/after", "‖r‖ after"),
                ("metrics/residual/observation", "χ² observations"),
                ("metrics/residual/prior", "χ² prior"),
                ("metrics/cost", "χ²"),
                ("metrics/iterations", "LM iterations"),
                ("metrics/nees/pose", "pose NEES"),
                ("metrics/nees/landmarks", "landmark NEES"),
                ("metrics/window/poses", "window poses"),
                ("metrics/window/landmarks", "window landmarks"),
                ("metrics/time/step_ms", "step"),
                ("metrics/time/frontend_ms", "front-end"),
                ("metrics/time/backend_ms", "back-end"),
                ("metrics/time/covariance_ms", "covariances"),
            ] {
                result = result.and(
                    t.stream
                        .log_static(format!("{}{path}", t.prefix), &styled(name)),
                );
            }
            if let Err(e) = result {
                self.errors.push(e.to_string());
            }
        }
    }

    /// Logs notes about the source at step 0.
    pub fn log_notes(&mut self, notes: &[String]) {
        self.each(|rec, p| {
            rec.set_time_sequence("step", 0);
            rec.set_duration_secs("time", 0.0);
            for n in notes {
                rec.log(
                    format!("{p}log"),
                    &TextLog::new(n.as_str()).with_level(TextLogLevel::INFO),
                )?;
            }
            Ok(())
        });
    }

    /// Logs one step: in full on the steps of the cadence; otherwise only its events and,
    /// when a trajectory chunk completes, that chunk. Rows are gathered into a block, sent
    /// every [`FLUSH_EVERY`] steps (the metric curves every [`SERIES_EVERY`]).
    pub fn log_step(&mut self, s: &Snapshot, m: &StepMetrics) {
        let step = s.step;
        let t = Time::of(s);
        self.last = Some(t);
        let full = self.cadence.records(step);
        let chunk_ends = (step + 1).is_multiple_of(TRAJECTORY_CHUNK);
        let scale = self.scale as f32;
        let trajectories = &mut self.block.trajectories;
        for (name, color, path, point) in [
            ("truth", TRUTH, &mut self.truth_path, s.truth),
            (
                "estimate",
                ESTIMATE,
                &mut self.estimate_path,
                Some(s.estimate),
            ),
        ] {
            let mut log = |(chunk, points): PathChunk| {
                trajectories.entry((name, chunk)).or_default().row(t).row(
                    [points],
                    color,
                    0.02 * scale,
                );
            };
            if let Some(finished) = point.and_then(|p| path.push(step, xy(&p.translation()))) {
                log(finished);
            }
            if let Some(current) = (full || chunk_ends).then(|| path.take_unlogged()).flatten() {
                log(current);
            }
        }
        if full {
            self.block.world(t, s, self.scale);
            self.block.metrics(t, s, m, self.timing);
        }
        self.block.events(t, s);
        if (step + 1).is_multiple_of(FLUSH_EVERY) {
            self.send_block((step + 1).is_multiple_of(SERIES_EVERY));
        }
    }

    /// Sends the block's chunks (with the curves' if `series`) to every target, then starts
    /// a flush of the stream without waiting for it: rows logged one by one (static data,
    /// notes) go out, while the file sink encodes the block as the estimator runs on. The
    /// SDK's bounded channels keep what is in flight bounded.
    fn send_block(&mut self, series: bool) {
        let chunks = match self.block.take(series) {
            Ok(chunks) => chunks,
            Err(e) => {
                self.errors.push(e.to_string());
                self.block = Block::default();
                return;
            }
        };
        if chunks.is_empty() {
            return;
        }
        for t in &self.targets {
            for (path, times, columns) in &chunks {
                if let Err(e) = t.stream.send_columns(
                    format!("{}{path}", t.prefix),
                    times.iter().cloned(),
                    columns.iter().cloned(),
                ) {
                    self.errors.push(e.to_string());
                }
            }
            if let Err(e) = t.stream.flush_async() {
                self.errors.push(e.to_string());
            }
        }
    }

    /// Sends what is pending and sets every stream's time to the last step logged.
    fn at_last_step(&mut self) {
        self.send_block(true);
        if let Some(t) = self.last {
            for target in &self.targets {
                t.set(&target.stream);
            }
        }
    }

    /// Logs the run's summary as `metrics/summary/*` scalars at the last step.
    pub fn log_summary(&mut self, s: &RunSummary) {
        let values = [
            ("online_position_rmse", s.online_position_rmse),
            ("online_heading_rmse", s.online_heading_rmse),
            ("final_position_rmse", s.final_position_rmse),
            ("rpe_position_rmse", s.rpe_position_rmse),
            ("rpe_heading_rmse", s.rpe_heading_rmse),
            ("mean_pose_nees", s.mean_pose_nees),
            ("mean_landmark_nees", s.mean_landmark_nees),
        ];
        self.at_last_step();
        self.each(|rec, p| {
            for (name, v) in values.iter().filter(|(_, v)| v.is_finite()) {
                rec.log(format!("{p}metrics/summary/{name}"), &Scalars::single(*v))?;
            }
            Ok(())
        });
    }

    /// Logs the final trajectory of every pose's last estimate, at the last step.
    pub fn log_final(&mut self, trajectory: &[(usize, Pose2)]) {
        let pts: Vec<[f32; 2]> = trajectory
            .iter()
            .map(|(_, p)| xy(&p.translation()))
            .collect();
        let steps: Vec<u32> = trajectory.iter().map(|(k, _)| *k as u32).collect();
        let strip = LineStrips2D::new([pts])
            .with_colors([Color::from_rgb(0, 190, 190)])
            .with_radii([0.025 * self.scale as f32]);
        let extra = AnyValues::default().with_component_from_data("steps", u32_array(steps));
        self.at_last_step();
        self.each(|rec, p| {
            rec.log(
                format!("{p}world/estimate/final_trajectory"),
                &[&strip as &dyn AsComponents, &extra],
            )
        });
    }
}

impl Drop for Recorder {
    /// Sends the steps not sent yet.
    fn drop(&mut self) {
        self.send_block(true);
    }
}

impl Observer for Recorder {
    fn on_step(&mut self, snapshot: &Snapshot, metrics: &StepMetrics) {
        self.log_step(snapshot, metrics);
    }

    fn on_finish(&mut self, estimator: &crate::estimator::Estimator, summary: &RunSummary) {
        self.log_final(&estimator.trajectory());
        self.log_summary(summary);
    }
}

/// Blueprint of `montecarlo.rrd`: per variant, side by side, the mean ± std position error
/// and the pose and landmark ANEES against their 95 % bounds.
pub fn montecarlo_blueprint(variants: &[String]) -> Blueprint {
    let columns: Vec<ContainerLike> = variants
        .iter()
        .map(|v| {
            let err = TimeSeriesView::new(format!("{v}: position error [m]"))
                .with_origin(format!("/{v}/position_error"));
            let pose = TimeSeriesView::new(format!("{v}: pose ANEES"))
                .with_origin(format!("/{v}/anees/pose"));
            let lms = TimeSeriesView::new(format!("{v}: landmark ANEES"))
                .with_origin(format!("/{v}/anees/landmarks"));
            Vertical::new([err.into(), pose.into(), lms.into()]).into()
        })
        .collect();
    Blueprint::new(Horizontal::new(columns))
        .with_auto_views(false)
        .with_auto_layout(false)
        .with_time_panel(TimePanel::new().with_timeline("step"))
}

/// Logs one variant's Monte Carlo curves under `/<variant>/`.
pub fn log_montecarlo(
    rec: &RecordingStream,
    variant: &str,
    color: Color,
    stats: &crate::montecarlo::StepStats,
    runs: usize,
) -> rerun::RecordingStreamResult<()> {
    let faded = {
        let [r, g, b, _] = color.to_array();
        Color::from_unmultiplied_rgba(r, g, b, 110)
    };
    let bound = Color::from_rgb(120, 120, 120);
    let style = |path: String, name: &str, c: Color, width: f32| {
        rec.log_static(
            path,
            &SeriesLines::new()
                .with_names([name])
                .with_colors([c])
                .with_widths([width]),
        )
    };
    let p = |s: &str| format!("{variant}/{s}");
    style(p("position_error/mean"), "mean", color, 2.0)?;
    style(p("position_error/mean_plus_std"), "mean + std", faded, 1.0)?;
    style(p("position_error/mean_minus_std"), "mean − std", faded, 1.0)?;
    for kind in ["pose", "landmarks"] {
        style(p(&format!("anees/{kind}/anees")), "ANEES", color, 2.0)?;
        style(
            p(&format!("anees/{kind}/upper_bound")),
            "95 % upper bound",
            bound,
            1.0,
        )?;
        style(
            p(&format!("anees/{kind}/lower_bound")),
            "95 % lower bound",
            bound,
            1.0,
        )?;
    }
    let (pl, pu) = crate::stats::anees_bounds(3, runs, crate::montecarlo::CONFIDENCE);
    let (ll, lu) = crate::stats::anees_bounds(2, runs, crate::montecarlo::CONFIDENCE);
    for (k, e) in stats.position_error.iter().enumerate() {
        rec.set_time_sequence("step", k as i64);
        if e.count() > 0 {
            rec.log(p("position_error/mean"), &Scalars::single(e.mean()))?;
            rec.log(
                p("position_error/mean_plus_std"),
                &Scalars::single(e.mean() + e.std()),
            )?;
            rec.log(
                p("position_error/mean_minus_std"),
                &Scalars::single(e.mean() - e.std()),
            )?;
        }
        for (kind, m, lo, hi) in [
            ("pose", &stats.pose_nees[k], pl, pu),
            ("landmarks", &stats.landmark_nees[k], ll, lu),
        ] {
            if m.count() == runs && runs > 0 {
                rec.log(
                    p(&format!("anees/{kind}/anees")),
                    &Scalars::single(m.mean()),
                )?;
                rec.log(
                    p(&format!("anees/{kind}/upper_bound")),
                    &Scalars::single(hi),
                )?;
                rec.log(
                    p(&format!("anees/{kind}/lower_bound")),
                    &Scalars::single(lo),
                )?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Vector2};
    use rerun::components::LineStrip2D;
    use rerun::external::arrow::array::{Array as _, AsArray as _};
    use rerun::external::arrow::datatypes::Float64Type;

    #[test]
    fn markers_grow_with_the_scene_beyond_25_metres() {
        let at = |x: f64, y: f64| Landmark {
            id: 0,
            position: nalgebra::Vector2::new(x, y),
        };
        assert_eq!(scene_scale(&[]), 1.0);
        assert_eq!(scene_scale(&[at(0.0, 0.0), at(20.0, 20.0)]), 1.0);
        assert_eq!(scene_scale(&[at(-100.0, 0.0), at(150.0, 40.0)]), 10.0);
    }

    #[test]
    fn strip_columns_serialise_as_line_strips() {
        let rows: [Vec<Vec<[f32; 2]>>; 3] = [
            vec![vec![[0.0, 1.0], [2.0, 3.0]], vec![[4.0, 5.0]]],
            vec![],
            vec![vec![[6.0, 7.0], [8.0, 9.0], [10.0, 11.0]]],
        ];
        let mut column = StripColumn::default();
        for row in &rows {
            column.push(row.iter().map(|s| s.iter().copied()));
        }
        let ours = column
            .take(LineStrips2D::descriptor_strips())
            .unwrap()
            .unwrap();
        let strips: Vec<LineStrip2D> = rows.iter().flatten().map(LineStrip2D::from).collect();
        let theirs = SerializedComponentBatch::new(
            LineStrip2D::to_arrow(strips.iter().map(Cow::Borrowed)).unwrap(),
            LineStrips2D::descriptor_strips(),
        )
        .partitioned(rows.iter().map(Vec::len))
        .unwrap();
        assert_eq!(ours.list_array, theirs.list_array);
        assert!(column
            .take(LineStrips2D::descriptor_strips())
            .unwrap()
            .is_none());
    }

    #[test]
    fn missing_covariances_are_nulls_not_numbers() {
        let c = Matrix3::new(1.0, 2.0, 3.0, 2.0, 5.0, 6.0, 3.0, 6.0, 9.0);
        let mut column = Column::<Float64>::default();
        column.push_opt(covariances::<3, 9>([Some(&c), None].into_iter()));
        let taken = column
            .take(ComponentDescriptor::partial("covariance"))
            .unwrap()
            .unwrap();
        let row = taken.list_array.value(0);
        let values = row.as_primitive::<Float64Type>();
        assert_eq!(values.len(), 18);
        assert_eq!(values.null_count(), 9);
        let first: Vec<f64> = (0..9).map(|i| values.value(i)).collect();
        assert_eq!(first, [1.0, 2.0, 3.0, 2.0, 5.0, 6.0, 3.0, 6.0, 9.0]);
        assert!((9..18).all(|i| values.is_null(i)));
    }

    #[test]
    fn ellipses_are_closed_and_on_the_95_percent_contour() {
        let center = Vector2::new(1.0, -2.0);
        let cov = Matrix2::new(0.5, 0.2, 0.2, 0.3);
        let points = ellipse(&center, &cov).unwrap();
        assert_eq!(points.len(), ELLIPSE_SEGMENTS + 1);
        assert_eq!(points.first(), points.last());
        let inv = cov.try_inverse().unwrap();
        for p in points {
            let d = Vector2::new(p[0] as f64, p[1] as f64) - center;
            assert!(((d.transpose() * inv * d)[0] - CHI2_2DOF_95).abs() < 1e-4);
        }
        assert!(ellipse(&center, &Matrix2::new(f64::NAN, 0.0, 0.0, 1.0)).is_none());
    }
}
