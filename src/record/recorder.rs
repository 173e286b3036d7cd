//! The recorder: a run's snapshots become blocks of rows sent to one or more streams (a
//! variant's own recording, its part of a comparison), on the steps a [`Cadence`] selects.

use super::block::Block;
use super::columns::{u32_array, xy, Time};
use super::{ESTIMATE, TRUTH};
use crate::estimator::Snapshot;
use crate::geometry::Pose2;
use crate::metrics::{RunSummary, StepMetrics};
use crate::runner::Observer;
use crate::step::Landmark;
use rerun::{
    AnyValues, AsComponents, Color, LineStrips2D, Points2D, RecordingStream, Scalars, SeriesLines,
    TextLog, TextLogLevel, Transform3D,
};
use std::num::NonZeroUsize;

/// Steps per block: the recorder gathers each entity's rows over a block of this many
/// steps and sends them as one chunk (deterministic chunk boundaries, bounded memory).
const FLUSH_EVERY: usize = 64;

/// Steps per chunk of a metric curve. A curve's rows are a few bytes each, and writing a
/// chunk costs about the same whatever its size, so curves go in longer chunks than the map.
const SERIES_EVERY: usize = 4 * FLUSH_EVERY;

/// Trajectories are split into entities of this many steps, each logged as it grows, so the
/// whole path stays visible while a step never re-logs more than this many points.
const TRAJECTORY_CHUNK: usize = 64;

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
    /// The estimate's colour: its variant's in every recording of an experiment.
    estimate: [u8; 4],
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
            estimate: ESTIMATE,
            block: Block::default(),
            scale: 1.0,
            last: None,
            errors: Vec::new(),
        }
    }

    /// Draws the estimate (pose, trajectory) in `color` instead of the default blue: the
    /// variant's colour, as its curves have in comparisons.
    pub fn with_estimate_color(mut self, color: Color) -> Self {
        self.estimate = color.to_array();
        self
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
        let estimate = Color::from(self.estimate);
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
                // A variant's own recording: its errors in its colour.
                None if name.ends_with("error [m]") || name.ends_with("error [rad]") => {
                    SeriesLines::new()
                        .with_names([name])
                        .with_colors([estimate])
                }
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
                ("metrics/loop_closures", "loop closures"),
                ("metrics/window/map_landmarks", "map landmarks"),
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
        // Truth thin and grey, the estimate coloured and thicker.
        for (name, color, width, path, point) in [
            ("truth", TRUTH, 0.018, &mut self.truth_path, s.truth),
            (
                "estimate",
                self.estimate,
                0.03,
                &mut self.estimate_path,
                Some(s.estimate),
            ),
        ] {
            let mut log = |(chunk, points): PathChunk| {
                trajectories.entry((name, chunk)).or_default().row(t).row(
                    [points],
                    color,
                    width * scale,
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
            self.block.world(t, s, self.scale, self.estimate);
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

    /// Logs the run's summary as `metrics/summary/*` scalars at the last step, and a
    /// warning in `log` when it lost tracking on most steps.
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
        let warning = crate::runner::tracking_warning(s);
        self.at_last_step();
        self.each(|rec, p| {
            for (name, v) in values.iter().filter(|(_, v)| v.is_finite()) {
                rec.log(format!("{p}metrics/summary/{name}"), &Scalars::single(*v))?;
            }
            if let Some(w) = &warning {
                rec.log(
                    format!("{p}log"),
                    &TextLog::new(w.as_str()).with_level(TextLogLevel::WARN),
                )?;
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
        // The estimate's colour, faded: the path as the estimator ended up with it.
        let [r, g, b, _] = self.estimate;
        let strip = LineStrips2D::new([pts])
            .with_colors([Color::from_unmultiplied_rgba(r, g, b, 110)])
            .with_radii([0.02 * self.scale as f32]);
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

/// Logs a run's summary table (markdown) as the static document at
/// [`super::blueprint::SUMMARY_ENTITY`], shown in a tab beside the configuration.
pub fn log_summary_table(
    rec: &RecordingStream,
    markdown: &str,
) -> rerun::RecordingStreamResult<()> {
    rec.log_static(
        super::blueprint::SUMMARY_ENTITY.trim_start_matches('/'),
        &rerun::TextDocument::from_markdown(format!("# Summary\n\n{markdown}")),
    )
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
