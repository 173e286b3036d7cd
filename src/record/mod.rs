//! Rerun recordings: snapshots become time-indexed entities, with a blueprint to view them.
//!
//! Entities live under an optional prefix (`/<variant>` in a comparison recording):
//! `world/truth/*`, `world/estimate/*`, `world/window/*`, `world/frontend/tracked`,
//! `world/observations`, `metrics/*`, `log` and the `summary` document. Values are true world coordinates; a static
//! transform on `world` mirrors y so that maps display with y pointing up.
//!
//! Recordings are reproducible: a fixed recording id, no wall-clock timeline, and chunk
//! boundaries that do not depend on wall time. Only `metrics/time/*` and the timing columns
//! of the `summary` document differ between two runs, and `--no-timing` leaves them out.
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
pub use recorder::{log_summary_table, Cadence, Recorder, Target};
pub use stream::{
    log_properties, parse_connect_url, reachable_viewer, OpenOptions, Recording,
    DEFAULT_CONNECT_URL,
};
pub use sweep::{log_sweep, SweepRow, SweptKey};

use rerun::Color;

/// Colours by role. Truth is light grey and drawn thin, the estimate in its variant's
/// colour and thicker, so the two tell apart on the viewer's dark and light themes alike.
pub(crate) const TRUTH: [u8; 4] = [130, 130, 130, 255];
pub(crate) const ESTIMATE: [u8; 4] = [30, 120, 230, 255];
pub(crate) const WINDOW: [u8; 4] = [240, 140, 20, 255];
pub(crate) const TRACKED: [u8; 4] = [220, 40, 60, 200];
pub(crate) const OBSERVATION: [u8; 4] = [40, 170, 90, 150];
pub(crate) const COVARIANCE: [u8; 4] = [230, 90, 230, 255];
/// A map-keeping window's landmarks outside the window, and their ellipses.
pub(crate) const MAP: [u8; 4] = [120, 80, 200, 255];
pub(crate) const MAP_COVARIANCE: [u8; 4] = [150, 110, 230, 200];

/// The variants' palette: red, blue, orange, green, purple, brown, pink, cyan.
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

/// A variant's colour, the same in every view and every recording: fixed for the built-in
/// variants' names (`frontend_only` red, `full_batch` blue, `window_no_prior` orange,
/// `window_prior` green, `window_map` purple, `window_prior_nofej` brown,
/// `window_map_nofej` pink); any other name picks a palette entry by a hash of the name,
/// so it keeps its colour whatever the list it is in.
pub fn variant_color(name: &str) -> Color {
    const BUILTIN: [&str; 7] = [
        "frontend_only",
        "full_batch",
        "window_no_prior",
        "window_prior",
        "window_map",
        "window_prior_nofej",
        "window_map_nofej",
    ];
    let index = BUILTIN.iter().position(|b| *b == name).unwrap_or_else(|| {
        // FNV-1a: stable across runs and platforms.
        let hash = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
        });
        (hash % PALETTE.len() as u64) as usize
    });
    let (r, g, b) = PALETTE[index];
    Color::from_rgb(r, g, b)
}

#[cfg(test)]
mod tests {
    use super::variant_color;

    #[test]
    fn a_variant_has_its_colour_by_name_not_by_place() {
        assert_eq!(
            variant_color("frontend_only"),
            rerun::Color::from_rgb(214, 39, 40)
        );
        assert_eq!(
            variant_color("window_map"),
            rerun::Color::from_rgb(148, 103, 189)
        );
        assert_eq!(variant_color("mine"), variant_color("mine"));
    }
}
