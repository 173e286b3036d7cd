//! `run.json`: what produced the outputs beside it, to cite a number with the build and
//! the configuration that gave it, and to run it again.
//!
//! Written by every command that runs variants (`run`, `ablate`, `montecarlo`) into the
//! same output set as the files it describes, so it is published with them or not at all.
//! The commit comes from the build (`build.rs` asks git; `unknown` outside a checkout).

use crate::config::Experiment;
use serde::Serialize;

/// The sidecar's file name.
pub const RUN_JSON: &str = "run.json";

/// The contents of `run.json`.
#[derive(Debug, Clone, Serialize)]
pub struct RunInfo {
    /// `swslam`.
    pub tool: &'static str,
    /// The crate version (`swslam --version`).
    pub version: &'static str,
    /// `git rev-parse HEAD` of the checkout the binary was built from, or `unknown`.
    pub commit: &'static str,
    /// Whether tracked files differed from that commit when the binary was built
    /// (`None`: unknown).
    pub dirty: Option<bool>,
    /// The subcommand (`run`, `ablate`, `montecarlo`).
    pub command: String,
    /// The command line as given (program name first).
    pub arguments: Vec<String>,
    /// The experiment file as given.
    pub experiment: String,
    /// The seed of the run (`montecarlo`: of its first run).
    pub seed: u64,
    /// `montecarlo`: the number of runs (seeds `seed .. seed + runs − 1`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub runs: Option<usize>,
    /// The variants run, in order.
    pub variants: Vec<String>,
    /// Whether wall-clock timings were left out (`--no-timing`).
    pub no_timing: bool,
    /// The files written with this one.
    pub outputs: Vec<String>,
    /// The resolved configuration (every key with its value, overrides applied) as TOML:
    /// save it as a `.toml` file to run the same experiment again.
    pub config: String,
}

impl RunInfo {
    /// The record of `command` on `experiment` writing `outputs`.
    pub fn new(command: &str, experiment: &Experiment, variants: &[String]) -> Self {
        let dirty = match env!("SWSLAM_GIT_DIRTY") {
            "true" => Some(true),
            "false" => Some(false),
            _ => None,
        };
        Self {
            tool: "swslam",
            version: env!("CARGO_PKG_VERSION"),
            commit: env!("SWSLAM_GIT_COMMIT"),
            dirty,
            command: command.to_string(),
            arguments: std::env::args().collect(),
            experiment: experiment.path.display().to_string(),
            seed: experiment.config.seed,
            runs: None,
            variants: variants.to_vec(),
            no_timing: false,
            outputs: Vec::new(),
            config: experiment.resolved_toml(),
        }
    }

    /// The JSON text, pretty-printed, ending with a newline.
    pub fn to_json(&self) -> String {
        // Serialising plain strings, numbers and lists cannot fail.
        let mut text = serde_json::to_string_pretty(self).unwrap_or_default();
        text.push('\n');
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_json_holds_the_build_and_a_configuration_that_loads_back() {
        let e = Experiment::from_str(std::path::Path::new("seed.toml"), crate::config::SEED_TOML)
            .unwrap();
        let mut info = RunInfo::new("ablate", &e, &["window_prior".into()]);
        info.outputs = vec!["summary.csv".into()];
        let value: serde_json::Value = serde_json::from_str(&info.to_json()).unwrap();
        assert_eq!(value["version"], env!("CARGO_PKG_VERSION"));
        let commit = value["commit"].as_str().unwrap();
        assert!(
            commit == "unknown"
                || (commit.len() == 40 && commit.chars().all(|c| c.is_ascii_hexdigit())),
            "{commit}"
        );
        assert_eq!(value["seed"], 0);
        assert_eq!(value["outputs"][0], "summary.csv");
        // The configuration is the experiment, key for key.
        let again = Experiment::from_str(
            std::path::Path::new("again.toml"),
            value["config"].as_str().unwrap(),
        )
        .unwrap();
        assert_eq!(again.resolved_toml(), e.resolved_toml());
    }
}
