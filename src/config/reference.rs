//! Tests that keep `experiments/reference.toml` true: it names every key the schema accepts
//! (the keys of a fully populated [`Config`], serialised), names no key the schema lacks,
//! runs as an experiment, and states the defaults the code has.

use super::*;
use std::collections::BTreeSet;
use std::path::Path;

const REFERENCE: &str = include_str!("../../experiments/reference.toml");

/// A configuration with every field given, so that serialising it writes every key. Struct
/// literals without `..` make a new field a compile error here, until it is given a value
/// (an `Option` must be `Some`, a map must hold an entry, for its keys to appear).
fn populated() -> Config {
    let lm = LmConfig::default();
    Config {
        seed: 0,
        world: WorldConfig {
            kind: WorldKind::Grid,
            x_range: Some([0.0, 1.0]),
            y_range: Some([0.0, 1.0]),
            spacing: Some(1.0),
            density: Some(1.0),
            seed: Some(1),
            file: Some("landmarks.csv".into()),
            loaded: Vec::new(),
        },
        motion: MotionConfig {
            initial_pose: [0.0; 3],
            control: [0.0; 3],
            steps: 1,
            dt: 1.0,
            trajectory: TrajectoryKind::Circle,
            waypoints: vec![[0.0, 0.0]],
            noise_sigma: [0.0; 3],
        },
        sensor: SensorConfig {
            range: 1.0,
            min_range: 0.0,
            model: SensorModel::Xy,
            noise_sigma: 1.0,
            range_sigma: 1.0,
            bearing_sigma: 1.0,
            fov: 1.0,
            p_miss: 0.0,
        },
        frontend: FrontendConfig {
            tracked: 1,
            min_tracked: 1,
            lm: lm.clone(),
        },
        backend: BackendConfig {
            window: 2,
            max_landmarks: Some(1),
            gauge_sigma: [1.0; 3],
            lm,
        },
        variants: VariantsConfig {
            run: vec!["v".into()],
            define: [(
                "v".to_string(),
                VariantDef {
                    mode: Mode::WindowPrior,
                    window: Some(2),
                    retire: Some(Retire::Anchored),
                    max_landmarks: Some(1),
                    max_iterations: Some(1),
                    initial_damping: Some(0.0),
                    covariance: Some(CovarianceFrom::Solve),
                },
            )]
            .into_iter()
            .collect(),
        },
        odometry: OdometryConfig {
            enabled: true,
            sigma: [1.0; 3],
        },
        dataset: Some(DatasetConfig {
            kind: DatasetKind::Mrclam,
            dir: Some("data".into()),
            robot: 1,
            max_steps: Some(1),
            sigma_v: 1.0,
            sigma_omega: 1.0,
        }),
        metrics: MetricsConfig {
            rpe_delta: 1,
            observability: true,
        },
        output: OutputConfig {
            dir: Some("runs".into()),
        },
    }
}

/// Dotted keys of a TOML table, a defined variant's name written `*`.
fn keys_of(table: &toml::Table, prefix: &str, out: &mut BTreeSet<String>) {
    for (k, v) in table {
        let key = if prefix == "variants.define" {
            format!("{prefix}.*")
        } else if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => keys_of(t, &key, out),
            _ => {
                out.insert(key);
            }
        }
    }
}

/// The schema's keys.
fn schema_keys() -> BTreeSet<String> {
    let text = toml::to_string(&populated()).unwrap();
    let table: toml::Table = text.parse().unwrap();
    let mut keys = BTreeSet::new();
    keys_of(&table, "", &mut keys);
    keys
}

/// Every key the reference names, given or commented out (`# key = value` under a
/// `[table]` or `# [table]` header), a defined variant's name written `*`.
fn reference_keys() -> BTreeSet<String> {
    let ident = |s: &str| {
        !s.is_empty()
            && s.chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '.')
    };
    let mut section = String::new();
    let mut keys = BTreeSet::new();
    for line in REFERENCE.lines() {
        let line = line.trim_start();
        let line = line.strip_prefix('#').map_or(line, str::trim_start);
        if let Some(rest) = line.strip_prefix('[') {
            if let Some((name, _)) = rest.split_once(']') {
                if ident(name) {
                    section = match name.strip_prefix("variants.define.") {
                        Some(_) => "variants.define.*".into(),
                        None => name.to_string(),
                    };
                }
            }
            continue;
        }
        let Some((key, _)) = line.split_once('=') else {
            continue;
        };
        let key = key.trim();
        if ident(key) && !key.contains('.') {
            keys.insert(if section.is_empty() {
                key.to_string()
            } else {
                format!("{section}.{key}")
            });
        }
    }
    keys
}

#[test]
fn the_reference_names_every_key_of_the_schema_and_no_other() {
    let schema = schema_keys();
    let reference = reference_keys();
    // A sanity check of the walk: a few keys from each level.
    for k in [
        "seed",
        "world.kind",
        "backend.lm.step_tolerance",
        "variants.define.*.retire",
    ] {
        assert!(schema.contains(k), "{k} not in {schema:?}");
    }
    let missing: Vec<_> = schema.difference(&reference).collect();
    assert!(
        missing.is_empty(),
        "experiments/reference.toml does not document {missing:?}"
    );
    let unknown: Vec<_> = reference.difference(&schema).collect();
    assert!(
        unknown.is_empty(),
        "experiments/reference.toml names keys the schema does not have: {unknown:?}"
    );
}

#[test]
fn the_reference_runs_and_writes_the_defaults_the_code_has() {
    let e = Experiment::from_str(Path::new("reference.toml"), REFERENCE).unwrap();
    let c = &e.config;
    // The keys it writes out with their default value hold the defaults.
    assert_eq!(c.motion.dt, MotionConfig::default().dt);
    assert_eq!(c.motion.trajectory, TrajectoryKind::default());
    assert_eq!(c.sensor.fov, default_fov());
    assert_eq!(c.frontend.min_tracked, default_min_tracked());
    assert_eq!(c.metrics.rpe_delta, MetricsConfig::default().rpe_delta);
    assert_eq!(c.world.kind, WorldKind::default());
    // The defaults its comments state.
    let lm = LmConfig::default();
    assert_eq!(
        (
            lm.max_iterations,
            lm.relative_cost_tolerance,
            lm.step_tolerance,
            lm.initial_damping
        ),
        (20, 1e-8, 1e-10, 1e-6)
    );
    assert!(REFERENCE.contains("Defaults: 20, 1e-8, 1e-10, 1e-6"));
    assert_eq!(
        (default_robot(), default_sigma_v(), default_sigma_omega()),
        (1, 0.05, 0.1)
    );
    // The same world, motion, sensor and estimator as the reference experiment.
    let seed = Experiment::from_str(Path::new("seed.toml"), SEED_TOML).unwrap();
    assert_eq!(
        toml::to_string(&c.sensor).unwrap(),
        toml::to_string(&seed.config.sensor).unwrap()
    );
    assert_eq!(
        toml::to_string(&c.backend).unwrap(),
        toml::to_string(&seed.config.backend).unwrap()
    );
}
