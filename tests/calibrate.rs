//! `swslam calibrate`: its output is TOML that sets exactly the noise keys the experiment
//! uses, with values near the simulated ones.

mod common;

use std::path::Path;

/// Runs `calibrate` on an experiment file with extra arguments; returns stdout parsed as
/// TOML.
fn calibrate(experiment: &Path, extra: &[&str]) -> toml::Table {
    let mut args = vec!["calibrate", experiment.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = common::swslam(&args, common::LIMIT);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    toml::from_str(&text).unwrap_or_else(|e| panic!("not TOML: {e}\n{text}"))
}

fn float(t: &toml::Table, table: &str, key: &str) -> f64 {
    t[table][key]
        .as_float()
        .unwrap_or_else(|| panic!("{table}.{key}"))
}

#[test]
fn calibrate_prints_toml_with_the_keys_of_each_sensor_model() {
    let xy = calibrate(
        Path::new("experiments/consistency.toml"),
        &["--steps", "200"],
    );
    assert_eq!(
        xy.keys().collect::<Vec<_>>(),
        ["odometry", "sensor"],
        "{xy:?}"
    );
    assert_eq!(xy["sensor"].as_table().unwrap().len(), 1, "{xy:?}");
    let sigma = float(&xy, "sensor", "noise_sigma");
    assert!((sigma / 0.1 - 1.0).abs() < 0.1, "{sigma}");
    let odometry = xy["odometry"]["sigma"].as_array().unwrap();
    let odometry: Vec<f64> = odometry.iter().map(|v| v.as_float().unwrap()).collect();
    assert_eq!(odometry.len(), 3);
    for (fitted, truth) in odometry.iter().zip([0.014, 0.014, 0.057]) {
        assert!((fitted / truth - 1.0).abs() < 0.15, "{odometry:?}");
    }

    let rb = calibrate(
        Path::new("experiments/consistency_range_bearing.toml"),
        &[
            "--steps",
            "200",
            "--robust",
            "--set",
            "sensor.range_sigma=0.5",
        ],
    );
    let sensor = rb["sensor"].as_table().unwrap();
    let mut keys: Vec<&String> = sensor.keys().collect();
    keys.sort();
    assert_eq!(keys, ["bearing_sigma", "range_sigma"]);
    // The override reaches the simulation: its noise is drawn with the set 0.5 m.
    let range = float(&rb, "sensor", "range_sigma");
    assert!((range / 0.5 - 1.0).abs() < 0.1, "{range}");
}

#[test]
fn calibrate_refuses_a_malformed_override() {
    let o = common::swslam(
        &[
            "calibrate",
            "experiments/consistency.toml",
            "--set",
            "robot",
        ],
        common::LIMIT,
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(
        common::stderr(&o).contains("KEY=VALUE"),
        "{}",
        common::stderr(&o)
    );
}
