//! A loaded experiment: an experiment file read, parsed, its CSV world loaded, validated,
//! and its variants resolved.

use super::{Config, Mode, Variant, WorldKind};
use crate::error::{Error, Result};
use crate::text::{self, Separator};
use std::path::{Path, PathBuf};

/// A loaded experiment: the configuration plus where it came from.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub name: String,
    pub path: PathBuf,
    pub config: Config,
}

impl Experiment {
    /// Reads, parses and validates an experiment file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_str(path, &text)
    }

    /// Parses and validates experiment text; `path` is used for messages and the name.
    pub fn from_str(path: &Path, text: &str) -> Result<Self> {
        Self::from_config(path, Self::parse_config(path, text)?)
    }

    /// Parses experiment text against the schema; errors carry their line and column.
    pub(super) fn parse_config(path: &Path, text: &str) -> Result<Config> {
        toml::from_str(text).map_err(|e| {
            let (line, column) = e
                .span()
                .map(|s| line_column(text, s.start))
                .unwrap_or((1, 1));
            Error::Parse {
                path: path.to_path_buf(),
                line,
                column,
                message: e.message().trim().to_string(),
            }
        })
    }

    /// A parsed configuration completed (its CSV world loaded) and validated.
    pub(super) fn from_config(path: &Path, config: Config) -> Result<Self> {
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "experiment".into());
        let mut experiment = Self {
            name,
            path: path.to_path_buf(),
            config,
        };
        experiment.load_world_file()?;
        experiment.validate()?;
        Ok(experiment)
    }

    /// Reads the landmarks of a CSV world (`id,x,y` per line; `#` comments and a header line
    /// starting with a letter are skipped), resolving the file against the experiment's
    /// directory.
    fn load_world_file(&mut self) -> Result<()> {
        let w = &mut self.config.world;
        let (WorldKind::Csv, Some(file)) = (w.kind, w.file.as_ref()) else {
            return Ok(());
        };
        let full = if file.is_absolute() {
            file.clone()
        } else {
            self.path.parent().unwrap_or(Path::new("")).join(file)
        };
        let text = text::read(&full)?;
        let mut loaded = Vec::new();
        let mut ids = std::collections::BTreeSet::new();
        for line in text::lines(&full, &text, Separator::Comma) {
            // A header line (`id,x,y`) before the data.
            if line.number == 1 && line.fields[0].starts_with(|c: char| c.is_ascii_alphabetic()) {
                continue;
            }
            line.expect_fields("", &["id", "x", "y"])?;
            let id = u32::try_from(line.id(0, "id")?)
                .map_err(|_| line.error("column `id`: landmark ids must fit in 32 bits"))?;
            let [x, y] = line.numbers::<2>(1, &["id", "x", "y"])?;
            if !ids.insert(id) {
                return Err(line.error(format!("landmark id {id} appears twice")).into());
            }
            loaded.push((id, [x, y]));
        }
        if loaded.is_empty() {
            return Err(Error::Invalid {
                path: self.path.clone(),
                key: "world.file".into(),
                reason: format!("{} holds no landmarks", full.display()),
            });
        }
        w.loaded = loaded;
        Ok(())
    }

    /// Default output directory: `output.dir` or `runs/<name>`.
    pub fn output_dir(&self) -> PathBuf {
        self.config
            .output
            .dir
            .clone()
            .unwrap_or_else(|| PathBuf::from("runs").join(&self.name))
    }

    /// The variants listed in `variants.run`, resolved.
    pub fn variants(&self) -> Result<Vec<Variant>> {
        self.config
            .variants
            .run
            .iter()
            .map(|n| self.variant(n))
            .collect()
    }

    /// Resolves one variant by name (defined ones first, then built-ins).
    pub fn variant(&self, name: &str) -> Result<Variant> {
        let backend = &self.config.backend;
        if let Some(def) = self.config.variants.define.get(name) {
            return Ok(Variant {
                name: name.to_string(),
                mode: def.mode,
                window: def.window.unwrap_or(backend.window),
                retire: def.retire.unwrap_or(def.mode.default_retire()),
                max_landmarks: def.max_landmarks.or(backend.max_landmarks),
                max_iterations: def.max_iterations,
                initial_damping: def.initial_damping,
                covariance: def.covariance,
            });
        }
        match Mode::ALL.iter().find(|m| m.name() == name) {
            Some(&mode) => Ok(Variant {
                max_landmarks: backend.max_landmarks,
                ..Variant::builtin(mode, backend.window)
            }),
            None => {
                let mut known: Vec<String> = Mode::ALL.iter().map(|m| m.name().into()).collect();
                known.extend(self.config.variants.define.keys().cloned());
                Err(self.invalid(
                    "variants.run",
                    format!("unknown variant `{name}`; known: {}", known.join(", ")),
                ))
            }
        }
    }

    pub(super) fn invalid(&self, key: &str, reason: impl Into<String>) -> Error {
        Error::Invalid {
            path: self.path.clone(),
            key: key.to_string(),
            reason: reason.into(),
        }
    }

    /// The resolved configuration as TOML (stored in every recording).
    pub fn resolved_toml(&self) -> String {
        toml::to_string(&self.config).unwrap_or_default()
    }
}

/// 1-based line and column of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before
        .rfind('\n')
        .map_or(before.chars().count(), |i| before[i + 1..].chars().count())
        + 1;
    (line, column)
}

#[cfg(test)]
mod tests {
    use super::super::SEED_TOML as SEED;
    use super::*;
    use crate::config::CovarianceFrom;

    fn parse(text: &str) -> Result<Experiment> {
        Experiment::from_str(Path::new("exp/test.toml"), text)
    }

    fn err(text: &str) -> String {
        parse(text)
            .expect_err("config should be rejected")
            .to_string()
    }

    #[test]
    fn seed_experiment_parses_with_the_reference_values() {
        let e = parse(SEED).unwrap();
        let c = &e.config;
        assert_eq!(e.name, "test");
        assert_eq!(c.motion.initial_pose, [12.0, 3.0, 0.0]);
        assert_eq!(c.motion.control, [0.6, 0.1, 0.1]);
        assert_eq!(c.motion.steps, 100);
        assert_eq!(c.sensor.range, 3.0);
        assert_eq!(c.sensor.min_range, 0.1);
        assert_eq!(c.sensor.noise_sigma, 0.05);
        assert_eq!(c.frontend.tracked, 5);
        assert_eq!(c.backend.window, 20);
        let names: Vec<_> = e.variants().unwrap().into_iter().map(|v| v.name).collect();
        assert_eq!(
            names,
            [
                "frontend_only",
                "full_batch",
                "window_no_prior",
                "window_prior",
                "window_map"
            ]
        );
        assert_eq!(e.output_dir(), PathBuf::from("runs/test"));
    }

    #[test]
    fn syntax_error_names_file_line_and_column() {
        let text = SEED.replacen("range = 3.0", "range = = 3.0", 1);
        let line = text
            .lines()
            .position(|l| l.contains("range = = 3.0"))
            .unwrap()
            + 1;
        let msg = err(&text);
        assert!(msg.starts_with(&format!("exp/test.toml:{line}:")), "{msg}");
    }

    #[test]
    fn unknown_key_names_file_line_column_and_key() {
        let text = SEED.replacen("[sensor]\n", "[sensor]\nfoV = 1.0\n", 1);
        let line = text.lines().position(|l| l == "foV = 1.0").unwrap() + 1;
        let msg = err(&text);
        assert!(
            msg.starts_with(&format!("exp/test.toml:{line}:1:")),
            "{msg}"
        );
        assert!(msg.contains("unknown field `foV`"), "{msg}");
    }

    #[test]
    fn unknown_section_is_rejected() {
        let msg = err(&format!("{SEED}\n[lidar]\nsigma = 1.0\n"));
        assert!(msg.contains("unknown field `lidar`"), "{msg}");
    }

    #[test]
    fn negative_noise_names_the_key() {
        let msg = err(&SEED.replacen("noise_sigma = 0.05", "noise_sigma = -0.05", 1));
        assert!(msg.contains("`sensor.noise_sigma`"), "{msg}");
        assert!(msg.contains("greater than 0"), "{msg}");
    }

    #[test]
    fn nan_is_rejected() {
        let msg = err(&SEED.replacen("range = 3.0", "range = nan", 1));
        assert!(msg.contains("`sensor.range`"), "{msg}");
        assert!(msg.contains("finite"), "{msg}");
        let msg = err(&SEED.replacen("control = [0.6, 0.1, 0.1]", "control = [0.6, nan, 0.1]", 1));
        assert!(msg.contains("`motion.control`"), "{msg}");
    }

    #[test]
    fn short_window_is_rejected() {
        let msg = err(&SEED.replacen("window = 20", "window = 1", 1));
        assert!(msg.contains("`backend.window`"), "{msg}");
        assert!(msg.contains("at least 2"), "{msg}");
    }

    #[test]
    fn zero_steps_is_rejected() {
        let msg = err(&SEED.replacen("steps = 100", "steps = 0", 1));
        assert!(msg.contains("`motion.steps`"), "{msg}");
    }

    #[test]
    fn wrong_type_names_the_position() {
        let text = SEED.replacen("steps = 100", "steps = \"many\"", 1);
        let line = text.lines().position(|l| l.starts_with("steps =")).unwrap() + 1;
        let msg = err(&text);
        assert!(msg.starts_with(&format!("exp/test.toml:{line}:")), "{msg}");
    }

    #[test]
    fn unknown_variant_lists_the_known_ones() {
        let msg = err(&SEED.replacen("\"window_prior\"", "\"window_magic\"", 1));
        assert!(msg.contains("unknown variant `window_magic`"), "{msg}");
        assert!(msg.contains("full_batch"), "{msg}");
    }

    #[test]
    fn defined_variant_overrides_the_window() {
        let text = SEED.replacen(
            "run = [",
            "define.w5 = { mode = \"window_prior\", window = 5 }\nrun = [\"w5\", ",
            1,
        );
        let e = parse(&text).unwrap();
        let v = e.variant("w5").unwrap();
        assert_eq!((v.mode, v.window), (Mode::WindowPrior, 5));
        assert_eq!(
            v.max_iterations, None,
            "no budget unless the variant sets one"
        );
    }

    #[test]
    fn an_iteration_budget_is_a_back_end_variant_of_at_least_one_iteration() {
        let with =
            |def: &str| SEED.replacen("run = [", &format!("define.b = {def}\nrun = [\"b\", "), 1);
        let e = parse(&with("{ mode = \"window_prior\", max_iterations = 1 }")).unwrap();
        assert_eq!(e.variant("b").unwrap().max_iterations, Some(1));
        let msg = err(&with("{ mode = \"window_prior\", max_iterations = 0 }"));
        assert!(
            msg.contains("variants.define.b.max_iterations") && msg.contains("at least 1"),
            "{msg}"
        );
        let msg = err(&with("{ mode = \"frontend_only\", max_iterations = 2 }"));
        assert!(msg.contains("no back-end"), "{msg}");
    }

    #[test]
    fn covariances_from_the_solve_and_an_undamped_start_are_back_end_variant_settings() {
        let with =
            |def: &str| SEED.replacen("run = [", &format!("define.b = {def}\nrun = [\"b\", "), 1);
        let e = parse(&with(
            "{ mode = \"window_prior_nofej\", initial_damping = 0, covariance = \"solve\" }",
        ))
        .unwrap();
        let v = e.variant("b").unwrap();
        assert_eq!(
            (v.initial_damping, v.covariance),
            (Some(0.0), Some(CovarianceFrom::Solve))
        );
        let v = e.variant("window_prior_rt").unwrap();
        assert_eq!(
            (v.max_iterations, v.initial_damping, v.covariance),
            (Some(1), Some(0.0), Some(CovarianceFrom::Solve)),
            "the reference experiment's real-time variant"
        );
        for mode in ["window_map", "window_no_prior", "full_batch"] {
            let msg = err(&with(&format!(
                "{{ mode = \"{mode}\", covariance = \"solve\" }}"
            )));
            assert!(
                msg.contains("variants.define.b.covariance") && msg.contains("with a prior"),
                "{mode}: {msg}"
            );
        }
        let e = parse(&with("{ mode = \"window_map\", covariance = \"final\" }")).unwrap();
        assert_eq!(
            e.variant("b").unwrap().covariance,
            Some(CovarianceFrom::Final)
        );
        let msg = err(&with(
            "{ mode = \"window_prior\", initial_damping = -1e-3 }",
        ));
        assert!(
            msg.contains("variants.define.b.initial_damping") && msg.contains("0 or more"),
            "{msg}"
        );
        let msg = err(&with("{ mode = \"frontend_only\", initial_damping = 1 }"));
        assert!(msg.contains("no back-end"), "{msg}");
    }

    #[test]
    fn line_column_counts_from_one() {
        assert_eq!(line_column("ab\ncd", 0), (1, 1));
        assert_eq!(line_column("ab\ncd", 4), (2, 2));
    }
}
