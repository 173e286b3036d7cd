//! `sweep.rrd`: every merged metric plotted against each swept key, one series per variant.
//!
//! Rerun plots scalars against a timeline, so each swept key gets its own sequence
//! timeline whose positions are the key's values ([`XAxis`]), and its plots live under
//! `/<key>/<metric>/<variant>/…`, logged on that timeline only. With several keys, a plot
//! against one key holds a series per variant *and* per combination of the other keys (a
//! *slice*): the colour is the variant's, the marker the slice's, and the name says both.
//! Each metric is drawn as its mean over the runs (the standard deviations are in
//! `sweep.csv`; as lines they would double the legend); the pose and landmark ANEES with
//! their 95 % bounds in grey, as in `montecarlo.rrd`.

use crate::montecarlo::Aggregate;
use rerun::components::MarkerShape;
use rerun::{
    Color, EntityPath, EntityPathPart, RecordingStream, Scalars, SeriesLines, SeriesPoints,
};
use toml::Value;

/// Largest power of ten a decimal key's values are scaled by to make timeline positions.
const MAX_DECIMALS: u32 = 6;

/// One swept key and the values it takes.
#[derive(Debug, Clone, Copy)]
pub struct SweptKey<'a> {
    pub key: &'a str,
    pub values: &'a [Value],
}

/// One merged row: a grid point (one value per swept key), a variant (its name picks the
/// colour) and its aggregate.
#[derive(Debug, Clone, Copy)]
pub struct SweepRow<'a> {
    pub values: &'a [Value],
    pub variant: &'a str,
    pub stats: &'a Aggregate,
}

/// Where a key's values sit on its timeline.
#[derive(Debug, Clone, PartialEq)]
pub struct XAxis {
    /// The timeline: the key itself (integers), `KEY × 10^k` (decimals scaled by the
    /// smallest power of ten that makes them integers) or `KEY (index)` (anything else,
    /// by its place in the list).
    pub timeline: String,
    /// The position of each value, in the order of the values.
    pub x: Vec<i64>,
}

impl XAxis {
    pub fn of(key: &str, values: &[Value]) -> Self {
        let numbers: Option<Vec<f64>> = values
            .iter()
            .map(|v| match v {
                Value::Integer(i) => Some(*i as f64),
                Value::Float(f) if f.is_finite() => Some(*f),
                _ => None,
            })
            .collect();
        if let Some(numbers) = numbers {
            for k in 0..=MAX_DECIMALS {
                let scale = 10f64.powi(k as i32);
                let scaled: Vec<f64> = numbers.iter().map(|v| v * scale).collect();
                let integral = scaled
                    .iter()
                    .all(|s| s.abs() < 9.0e15 && (s - s.round()).abs() <= 1e-9 * s.abs().max(1.0));
                if integral {
                    return Self {
                        timeline: if k == 0 {
                            key.to_string()
                        } else {
                            format!("{key} × {}", 10u64.pow(k))
                        },
                        x: scaled.iter().map(|s| s.round() as i64).collect(),
                    };
                }
            }
        }
        Self {
            timeline: format!("{key} (index)"),
            x: (0..values.len() as i64).collect(),
        }
    }
}

/// An entity path from parts taken as they are (a key holds `.`, a slice `=` and `,`).
pub(crate) fn path(parts: &[&str]) -> EntityPath {
    parts.iter().map(|p| EntityPathPart::new(*p)).collect()
}

/// The other keys' values of a row, for the plots against key `a`: a label and an index.
fn slice(keys: &[SweptKey<'_>], a: usize, values: &[Value]) -> (String, usize) {
    let mut label = Vec::new();
    let mut index = 0;
    for (b, k) in keys.iter().enumerate().filter(|(b, _)| *b != a) {
        let v = &values[b];
        label.push(format!("{}={}", k.key, crate::config::display_value(v)));
        index = index * k.values.len() + k.values.iter().position(|x| x == v).unwrap_or(0);
    }
    (label.join(", "), index)
}

/// Marker of the `i`-th slice.
fn marker(i: usize) -> MarkerShape {
    const MARKERS: [MarkerShape; 10] = [
        MarkerShape::Circle,
        MarkerShape::Diamond,
        MarkerShape::Square,
        MarkerShape::Up,
        MarkerShape::Down,
        MarkerShape::Cross,
        MarkerShape::Plus,
        MarkerShape::Left,
        MarkerShape::Right,
        MarkerShape::Asterisk,
    ];
    MARKERS[i % MARKERS.len()]
}

/// Metrics plotted first, in this order; the others follow alphabetically.
pub(crate) const HEADLINE: [&str; 4] = [
    "online_position_rmse",
    "final_position_rmse",
    "pose_anees",
    "landmark_anees",
];

/// The plots of a sweep, by entity name: each metric and the two ANEES, the headline first.
pub(crate) fn plots(metrics: impl IntoIterator<Item = String>) -> Vec<String> {
    let mut names: Vec<String> = metrics.into_iter().collect();
    names.extend(["pose_anees".into(), "landmark_anees".into()]);
    names.sort_by_key(|n| {
        (
            HEADLINE
                .iter()
                .position(|h| h == n)
                .unwrap_or(HEADLINE.len()),
            n.clone(),
        )
    });
    names
}

/// Logs every row against every swept key: under `/<key>/<metric>/<variant>[/<slice>]/mean`
/// the mean of each metric, under `/<key>/<kind>_anees/<variant>[/<slice>]/anees` the
/// ANEES, and under `/<key>/<kind>_anees/bounds/{upper,lower}` its 95 % bounds (at each
/// position those for the fewest runs there, the widest, when a partial merge mixes counts).
pub fn log_sweep(
    rec: &RecordingStream,
    keys: &[SweptKey<'_>],
    rows: &[SweepRow<'_>],
) -> rerun::RecordingStreamResult<()> {
    let grey = Color::from_rgb(120, 120, 120);
    for (a, key) in keys.iter().enumerate() {
        let axis = XAxis::of(key.key, key.values);
        // Never empty: a key is not.
        let timeline = rerun::TimelineName::try_new(&axis.timeline)
            .unwrap_or_else(|_| rerun::TimelineName::from("value"));
        let at = |row: &SweepRow<'_>| {
            let i = key
                .values
                .iter()
                .position(|v| v == &row.values[a])
                .unwrap_or(0);
            axis.x[i]
        };
        let mut styled = std::collections::BTreeSet::new();
        for row in rows {
            let (slice_label, slice_index) = slice(keys, a, row.values);
            let name = if slice_label.is_empty() {
                row.variant.to_string()
            } else {
                format!("{}, {slice_label}", row.variant)
            };
            let leaf = |plot: &str, tail: &str| {
                let mut parts = vec![key.key, plot, row.variant];
                if !slice_label.is_empty() {
                    parts.push(&slice_label);
                }
                parts.push(tail);
                path(&parts)
            };
            let mut values: Vec<(String, &str, f64)> = row
                .stats
                .metrics
                .iter()
                .map(|(m, s)| (m.clone(), "mean", s.mean))
                .collect();
            values.push(("pose_anees".into(), "anees", row.stats.pose.anees));
            values.push(("landmark_anees".into(), "anees", row.stats.landmarks.anees));
            for (plot, tail, _) in &values {
                if styled.insert(leaf(plot, tail)) {
                    let color = super::variant_color(row.variant);
                    rec.log_static(
                        leaf(plot, tail),
                        &SeriesLines::new()
                            .with_names([name.as_str()])
                            .with_colors([color])
                            .with_widths([2.0]),
                    )?;
                    rec.log_static(
                        leaf(plot, tail),
                        &SeriesPoints::new()
                            .with_names([name.as_str()])
                            .with_colors([color])
                            .with_markers([marker(slice_index)])
                            .with_marker_sizes([4.0]),
                    )?;
                }
            }
            rec.reset_time();
            rec.set_time_sequence(timeline, at(row));
            for (plot, tail, v) in &values {
                if v.is_finite() {
                    rec.log(leaf(plot, tail), &Scalars::single(*v))?;
                }
            }
        }
        // The bounds: at each position, those of the fewest runs.
        let mut fewest: std::collections::BTreeMap<i64, &SweepRow<'_>> = Default::default();
        for row in rows {
            let slot = fewest.entry(at(row)).or_insert(row);
            if row.stats.runs < slot.stats.runs {
                *slot = row;
            }
        }
        for plot in ["pose_anees", "landmark_anees"] {
            for (tail, label) in [("upper", "95 % upper bound"), ("lower", "95 % lower bound")] {
                rec.log_static(
                    path(&[key.key, plot, "bounds", tail]),
                    &SeriesLines::new()
                        .with_names([label])
                        .with_colors([grey])
                        .with_widths([1.0]),
                )?;
            }
        }
        for (x, row) in &fewest {
            rec.reset_time();
            rec.set_time_sequence(timeline, *x);
            for (plot, c) in [
                ("pose_anees", &row.stats.pose),
                ("landmark_anees", &row.stats.landmarks),
            ] {
                for (tail, v) in [("upper", c.upper), ("lower", c.lower)] {
                    rec.log(path(&[key.key, plot, "bounds", tail]), &Scalars::single(v))?;
                }
            }
        }
    }
    rec.reset_time();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_become_timeline_positions() {
        let ints = [Value::Integer(5), Value::Integer(40), Value::Integer(10)];
        assert_eq!(
            XAxis::of("backend.window", &ints),
            XAxis {
                timeline: "backend.window".into(),
                x: vec![5, 40, 10]
            }
        );
        let decimals = [Value::Float(0.03), Value::Float(0.05), Value::Float(0.125)];
        assert_eq!(
            XAxis::of("sensor.noise_sigma", &decimals),
            XAxis {
                timeline: "sensor.noise_sigma × 1000".into(),
                x: vec![30, 50, 125]
            }
        );
        let words = [Value::String("grid".into()), Value::String("random".into())];
        assert_eq!(
            XAxis::of("world.kind", &words),
            XAxis {
                timeline: "world.kind (index)".into(),
                x: vec![0, 1]
            }
        );
        let fine = [Value::Float(1e-9), Value::Float(2e-9)];
        assert_eq!(XAxis::of("k", &fine).timeline, "k (index)");
    }
}
