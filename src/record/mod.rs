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
//!
//! The parts: [`stream`] opens a recording (a file written by [`rrd_file`], and optionally
//! a live viewer, [`viewer`]), [`blueprint`] lays out what a user sees first, [`columns`]
//! encodes rows of components as Arrow columns, [`block`] says what one step logs, and
//! [`recorder`] turns a run's snapshots into blocks; [`montecarlo`] plots a Monte Carlo
//! evaluation and [`sweep`] a merged sweep against its swept keys.

mod block;
mod blueprint;
mod columns;
mod montecarlo;
mod recorder;
mod rrd_file;
mod stream;
mod sweep;
mod viewer;

pub use blueprint::{
    comparison_blueprint, montecarlo_blueprint, montecarlo_blueprint_with, sweep_blueprint,
    variant_blueprint,
};
pub use montecarlo::log_montecarlo;
pub use recorder::{Cadence, Recorder, Target};
pub use stream::{
    log_properties, parse_connect_url, reachable_viewer, OpenOptions, Recording,
    DEFAULT_CONNECT_URL,
};
pub use sweep::{log_sweep, SweepRow, SweptKey};

use rerun::Color;

/// Colours by role.
pub(crate) const TRUTH: [u8; 4] = [90, 90, 90, 255];
pub(crate) const ESTIMATE: [u8; 4] = [30, 120, 230, 255];
pub(crate) const WINDOW: [u8; 4] = [240, 140, 20, 255];
pub(crate) const TRACKED: [u8; 4] = [220, 40, 60, 255];
pub(crate) const OBSERVATION: [u8; 4] = [40, 170, 90, 150];
pub(crate) const COVARIANCE: [u8; 4] = [200, 60, 200, 220];
/// A map-keeping window's landmarks outside the window, and their ellipses.
pub(crate) const MAP: [u8; 4] = [120, 80, 200, 255];
pub(crate) const MAP_COVARIANCE: [u8; 4] = [120, 80, 200, 150];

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
