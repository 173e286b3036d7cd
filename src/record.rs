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
use rerun::external::arrow::array::{ArrayRef, Float64Array, UInt32Array};
use rerun::external::re_uri::ProxyUri;
use rerun::log::ChunkBatcherConfig;
use rerun::sink::{FileSink, GrpcSink, LogSink};
use rerun::{
    AnyValues, Arrows2D, AsComponents, Color, LineStrips2D, Points2D, RecordingStream,
    RecordingStreamBuilder, Scalars, SeriesLines, TextLog, TextLogLevel, Transform3D,
};
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The viewer address `--connect` uses by default.
pub const DEFAULT_CONNECT_URL: &str = "rerun+http://127.0.0.1:9876/proxy";

/// χ² quantile for 95 % with 2 degrees of freedom: ellipses of `xᵀ P⁻¹ x = 5.991`.
const CHI2_2DOF_95: f64 = 5.991_464_547_107_979;

/// Steps between flushes of the recording streams (deterministic chunk boundaries, bounded
/// memory).
const FLUSH_EVERY: usize = 64;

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
        // recorder flushes every `FLUSH_EVERY` steps instead.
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

/// The 95 % confidence ellipse of a 2-D Gaussian as a closed polyline.
pub fn ellipse(center: &nalgebra::Vector2<f64>, cov: &Matrix2<f64>) -> Option<Vec<[f32; 2]>> {
    if cov.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let eig = SymmetricEigen::new(*cov);
    let axes = eig.eigenvalues.map(|l| (CHI2_2DOF_95 * l.max(0.0)).sqrt());
    let n = 36;
    Some(
        (0..=n)
            .map(|k| {
                let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                let local = nalgebra::Vector2::new(axes[0] * a.cos(), axes[1] * a.sin());
                xy(&(center + eig.eigenvectors * local))
            })
            .collect(),
    )
}

fn f64_array(v: Vec<f64>) -> ArrayRef {
    Arc::new(Float64Array::from(v))
}

fn u32_array(v: Vec<u32>) -> ArrayRef {
    Arc::new(UInt32Array::from(v))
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

/// Logs snapshots of one run to one or more targets.
pub struct Recorder {
    targets: Vec<Target>,
    timing: bool,
    cadence: Cadence,
    truth_path: Path2,
    estimate_path: Path2,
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
        let pts = Points2D::new(landmarks.iter().map(|l| xy(&l.position)))
            .with_radii([0.06f32])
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
    /// when a trajectory chunk completes, that chunk.
    pub fn log_step(&mut self, s: &Snapshot, m: &StepMetrics) {
        let step = s.step;
        let full = self.cadence.records(step);
        let chunk_ends = (step + 1).is_multiple_of(TRAJECTORY_CHUNK);
        let mut paths: Vec<(&str, [u8; 4], PathChunk)> = Vec::new();
        for (name, color, path, point) in [
            ("truth", TRUTH, &mut self.truth_path, s.truth),
            (
                "estimate",
                ESTIMATE,
                &mut self.estimate_path,
                Some(s.estimate),
            ),
        ] {
            if let Some(pose) = point {
                paths.extend(
                    path.push(step, xy(&pose.translation()))
                        .map(|c| (name, color, c)),
                );
            }
            if full || chunk_ends {
                paths.extend(path.take_unlogged().map(|c| (name, color, c)));
            }
        }
        let timing = self.timing;
        self.each(|rec, p| {
            rec.set_time_sequence("step", step as i64);
            rec.set_duration_secs("time", s.time.max(0.0));
            for (name, color, (chunk, points)) in &paths {
                rec.log(
                    format!("{p}world/{name}/trajectory/{chunk:05}"),
                    &LineStrips2D::new([points.clone()])
                        .with_colors([*color])
                        .with_radii([0.02f32]),
                )?;
            }
            if full {
                log_world(rec, p, s)?;
                log_metrics(rec, p, s, m, timing)?;
            }
            log_events(rec, p, s)
        });
        if (step + 1).is_multiple_of(FLUSH_EVERY) {
            for t in &self.targets {
                if let Err(e) = t.stream.flush_blocking() {
                    self.errors.push(e.to_string());
                }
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
            .with_radii([0.025f32]);
        let extra = AnyValues::default().with_component_from_data("steps", u32_array(steps));
        self.each(|rec, p| {
            rec.log(
                format!("{p}world/estimate/final_trajectory"),
                &[&strip as &dyn AsComponents, &extra],
            )
        });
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

/// The map entities of one step (trajectories are logged by [`Recorder::log_step`]).
fn log_world(rec: &RecordingStream, p: &str, s: &Snapshot) -> rerun::RecordingStreamResult<()> {
    if let Some(t) = s.truth {
        rec.log(
            format!("{p}world/truth/pose"),
            &Arrows2D::from_vectors([heading(&t, 0.6)])
                .with_origins([xy(&t.translation())])
                .with_colors([TRUTH])
                .with_radii([0.04f32]),
        )?;
    }
    let est = &s.estimate;
    let cov9: Vec<f64> = s
        .covariance
        .map(|c| c.transpose().iter().copied().collect())
        .unwrap_or_default();
    rec.log(
        format!("{p}world/estimate/pose"),
        &[
            &Arrows2D::from_vectors([heading(est, 0.6)])
                .with_origins([xy(&est.translation())])
                .with_colors([ESTIMATE])
                .with_radii([0.05f32]) as &dyn AsComponents,
            &AnyValues::default()
                .with_component_from_data("pose", f64_array(vec![est.x, est.y, est.theta]))
                .with_component_from_data("covariance", f64_array(cov9)),
        ],
    )?;

    // Window poses with their covariances (row-major 3x3 each).
    let wp = &s.window_poses;
    rec.log(
        format!("{p}world/window/poses"),
        &[
            &Arrows2D::from_vectors(wp.iter().map(|e| heading(&e.pose, 0.35)))
                .with_origins(wp.iter().map(|e| xy(&e.pose.translation())))
                .with_colors([WINDOW])
                .with_radii([0.025f32]) as &dyn AsComponents,
            &AnyValues::default()
                .with_component_from_data(
                    "steps",
                    u32_array(wp.iter().map(|e| e.step as u32).collect()),
                )
                .with_component_from_data(
                    "covariance",
                    f64_array(
                        wp.iter()
                            .flat_map(|e| {
                                e.covariance
                                    .map(|c| c.transpose().iter().copied().collect::<Vec<_>>())
                                    .unwrap_or_else(|| vec![f64::NAN; 9])
                            })
                            .collect(),
                    ),
                ),
        ],
    )?;
    let pose_ellipses: Vec<Vec<[f32; 2]>> = wp
        .iter()
        .filter_map(|e| {
            let c = e.covariance?;
            ellipse(
                &e.pose.translation(),
                &c.fixed_view::<2, 2>(0, 0).into_owned(),
            )
        })
        .collect();
    rec.log(
        format!("{p}world/window/pose_covariance"),
        &LineStrips2D::new(pose_ellipses)
            .with_colors([COVARIANCE])
            .with_radii([0.012f32]),
    )?;

    let wl = &s.window_landmarks;
    rec.log(
        format!("{p}world/window/landmarks"),
        &[
            &Points2D::new(wl.iter().map(|l| xy(&l.position)))
                .with_colors([WINDOW])
                .with_radii([0.08f32])
                .with_labels(wl.iter().map(|l| l.id.to_string()))
                .with_show_labels(false) as &dyn AsComponents,
            &AnyValues::default()
                .with_component_from_data("ids", u32_array(wl.iter().map(|l| l.id).collect()))
                .with_component_from_data(
                    "covariance",
                    f64_array(
                        wl.iter()
                            .flat_map(|l| {
                                l.covariance
                                    .map(|c| c.transpose().iter().copied().collect::<Vec<_>>())
                                    .unwrap_or_else(|| vec![f64::NAN; 4])
                            })
                            .collect(),
                    ),
                ),
        ],
    )?;
    let lm_ellipses: Vec<Vec<[f32; 2]>> = wl
        .iter()
        .filter_map(|l| ellipse(&l.position, &l.covariance?))
        .collect();
    rec.log(
        format!("{p}world/window/landmark_covariance"),
        &LineStrips2D::new(lm_ellipses)
            .with_colors([COVARIANCE])
            .with_radii([0.01f32]),
    )?;

    rec.log(
        format!("{p}world/frontend/tracked"),
        &[
            &Points2D::new(s.tracked.iter().map(|(_, l)| xy(l)))
                .with_colors([TRACKED])
                .with_radii([0.14f32])
                .with_labels(s.tracked.iter().map(|(id, _)| id.to_string()))
                .with_show_labels(true)
                .with_draw_order(25.0f32) as &dyn AsComponents,
            &AnyValues::default().with_component_from_data(
                "ids",
                u32_array(s.tracked.iter().map(|(id, _)| *id).collect()),
            ),
        ],
    )?;

    let origin = xy(&est.translation());
    rec.log(
        format!("{p}world/observations"),
        &[
            &LineStrips2D::new(
                s.observations
                    .iter()
                    .map(|o| vec![origin, xy(&s.sensor.landmark(est, &o.z))]),
            )
            .with_colors([OBSERVATION])
            .with_radii([0.008f32]) as &dyn AsComponents,
            &AnyValues::default().with_component_from_data(
                "ids",
                u32_array(s.observations.iter().map(|o| o.id).collect()),
            ),
        ],
    )
}

fn log_metrics(
    rec: &RecordingStream,
    p: &str,
    s: &Snapshot,
    m: &StepMetrics,
    timing: bool,
) -> rerun::RecordingStreamResult<()> {
    use crate::backend::factors::FactorKind;
    let scalar = |path: &str, v: f64| rec.log(format!("{p}metrics/{path}"), &Scalars::single(v));
    if let Some(e) = m.position_error {
        scalar("error/position", e)?;
    }
    if let Some(e) = m.heading_error {
        scalar("error/heading", e)?;
    }
    if let Some(n) = m.pose_nees {
        scalar("nees/pose", n)?;
    }
    if let Some(n) = m.landmark_nees {
        scalar("nees/landmarks", n)?;
    }
    if let Some(r) = s.backend.as_ref().or(s.frontend.as_ref()) {
        scalar("residual/before", r.chi2_before.sqrt())?;
        scalar("residual/after", r.chi2_after.sqrt())?;
        let kind = |k| r.chi2_by_kind.get(&k).copied().unwrap_or(0.0);
        scalar("residual/observation", kind(FactorKind::Observation))?;
        scalar(
            "residual/prior",
            kind(FactorKind::Prior) + kind(FactorKind::Gauge),
        )?;
        scalar("cost", r.chi2_after)?;
        scalar("iterations", r.iterations as f64)?;
    }
    scalar("window/poses", s.window_poses.len() as f64)?;
    scalar("window/landmarks", s.window_landmarks.len() as f64)?;
    if timing {
        scalar("time/step_ms", s.timing.step_ms())?;
        scalar("time/frontend_ms", s.timing.frontend_ms)?;
        scalar("time/backend_ms", s.timing.backend_ms)?;
        scalar("time/covariance_ms", s.timing.covariance_ms)?;
    }
    Ok(())
}

fn log_events(rec: &RecordingStream, p: &str, s: &Snapshot) -> rerun::RecordingStreamResult<()> {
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
        rec.log(format!("{p}log"), &TextLog::new(text).with_level(level))?;
    }
    Ok(())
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
