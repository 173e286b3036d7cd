//! Noise models fitted to data: the measurement and odometry residuals at the true states,
//! and the maximum-likelihood standard deviations of the noise the experiment configures.
//!
//! With the truth known (a simulation, or MRCLAM's Vicon poses and surveyed landmarks),
//! every residual is a draw of the noise:
//!
//! ```text
//! observation:  r = z ⊟ h(x, l)                 (x/y: both coordinates share σ;
//!                                                range-bearing: σ_r and σ_b apart)
//! odometry:     e = u ⊟ between(x_{k−1}, x_k)   (in the frame of x_{k−1})
//! ```
//!
//! A scalar σ over `n` zero-mean residuals has the maximum-likelihood estimate
//! `σ̂² = Σ rᵢ² / n`, and since `n σ̂² / σ² ~ χ²_n`, the 95 % interval
//! `σ̂ √(n / χ²_n(0.975)) ≤ σ ≤ σ̂ √(n / χ²_n(0.025))`. That fits `sensor.noise_sigma`,
//! `sensor.range_sigma`, `sensor.bearing_sigma` and each component of `odometry.sigma`.
//!
//! MRCLAM's odometry is integrated from velocity commands with errors `σ_v`, `σ_ω` per
//! command piece, plus the floor `odometry.sigma` ([`crate::dataset::mrclam`]); the first-order
//! covariance is linear in the variances, `Σₖ = σ_v² Aₖ + σ_ω² Bₖ + F`. `Aₖ`, `Bₖ` and `F`
//! are read back from the dataset loader itself (steps built with three settings of
//! `(σ_v, σ_ω)`), and `(σ_v, σ_ω)` maximise `−½ Σₖ (ln det Σₖ + eₖᵀ Σₖ⁻¹ eₖ)`; their
//! intervals come from the curvature of that log-likelihood in `ln σ` (Fisher information).
//!
//! Real data has outliers (a barcode misread, a reflection). With `robust`, each fit is
//! repeated on the residuals within the 99.9 % χ² gate of the previous fit until the set
//! settles, and the variance is corrected for the truncation:
//! `E[q | q < c] = d · P(χ²_{d+2} < c) / P(χ²_d < c)` for a `d`-dof residual. For Gaussian
//! data this removes 0.1 % of the residuals and leaves σ unbiased; a gross outlier, which
//! would inflate the plain estimate, is ignored.

use crate::config::{Config, DatasetKind, SensorModel};
use crate::geometry::wrap_angle;
use crate::stats::{chi2_quantile, gamma_p};
use crate::step::Source;
use nalgebra::{Matrix3, Vector3};
use std::collections::HashMap;
use std::fmt::Write as _;

/// Why an experiment cannot be calibrated.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CalibrateError {
    /// The source has no true poses (Victoria Park) or no true landmarks.
    #[error("the source has no ground truth ({0}); calibration needs the true poses and landmarks: a simulation, or MRCLAM's Vicon poses and surveyed landmarks")]
    NoTruth(&'static str),
    /// Too few residuals to fit a key.
    #[error("only {count} residuals for `{key}`; at least {min} are needed to fit it")]
    TooFew {
        key: &'static str,
        count: usize,
        min: usize,
    },
}

/// Fewest residuals a σ is fitted from.
const MIN_RESIDUALS: usize = 10;
/// The outlier gate of the robust fit: the 99.9 % quantile of the residual's χ².
const GATE: f64 = 0.999;
/// Confidence of the reported intervals.
const CONFIDENCE: f64 = 0.95;

/// One fitted standard deviation.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// The experiment key it sets, e.g. `sensor.range_sigma`, `odometry.sigma[2]`.
    pub key: &'static str,
    pub unit: &'static str,
    /// The value the experiment has now.
    pub configured: f64,
    pub sigma: f64,
    /// 95 % interval.
    pub lower: f64,
    pub upper: f64,
    /// Residuals used, and left out by the robust gate.
    pub used: usize,
    pub rejected: usize,
}

/// Every noise parameter the experiment uses, fitted.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub robust: bool,
    pub fits: Vec<Fit>,
}

/// The truncation factor `E[q | q < c] / d` of a `d`-dof χ² gated at `c`.
fn truncation(dof: f64, c: f64) -> f64 {
    // P(χ²_k < c) = P(k/2, c/2), the regularised lower incomplete gamma function.
    gamma_p(dof / 2.0 + 1.0, c / 2.0) / gamma_p(dof / 2.0, c / 2.0)
}

/// Maximum-likelihood σ of zero-mean scalar residuals, gated when `robust`.
fn fit_scalar(
    key: &'static str,
    unit: &'static str,
    configured: f64,
    residuals: &[f64],
    robust: bool,
) -> Result<Fit, CalibrateError> {
    let too_few = |count| CalibrateError::TooFew {
        key,
        count,
        min: MIN_RESIDUALS,
    };
    let finite: Vec<f64> = residuals
        .iter()
        .copied()
        .filter(|r| r.is_finite())
        .collect();
    if finite.len() < MIN_RESIDUALS {
        return Err(too_few(finite.len()));
    }
    let mean_sq = |rs: &[f64]| rs.iter().map(|r| r * r).sum::<f64>() / rs.len() as f64;
    let mut var = mean_sq(&finite);
    let mut used = finite.len();
    if robust {
        let c = chi2_quantile(GATE, 1.0);
        let kappa = truncation(1.0, c);
        for _ in 0..50 {
            let kept: Vec<f64> = finite
                .iter()
                .copied()
                .filter(|r| r * r <= c * var)
                .collect();
            if kept.len() < MIN_RESIDUALS {
                return Err(too_few(kept.len()));
            }
            let next = mean_sq(&kept) / kappa;
            let settled = kept.len() == used && (next - var).abs() <= 1e-12 * var;
            used = kept.len();
            var = next;
            if settled {
                break;
            }
        }
    }
    let sigma = var.sqrt();
    let n = used as f64;
    let tail = (1.0 - CONFIDENCE) / 2.0;
    Ok(Fit {
        key,
        unit,
        configured,
        sigma,
        lower: sigma * (n / chi2_quantile(1.0 - tail, n)).sqrt(),
        upper: sigma * (n / chi2_quantile(tail, n)).sqrt(),
        used,
        rejected: finite.len() - used,
    })
}

/// Observation residuals `z ⊟ h(x, l)` at the true states, as (first, second) component.
fn observation_residuals(
    config: &Config,
    source: &Source,
) -> Result<Vec<(f64, f64)>, CalibrateError> {
    let landmarks: HashMap<u32, nalgebra::Vector2<f64>> = source
        .landmarks
        .iter()
        .map(|l| (l.id, l.position))
        .collect();
    if landmarks.is_empty() {
        return Err(CalibrateError::NoTruth("no true landmarks"));
    }
    let model = config.sensor.model;
    let mut out = Vec::new();
    for step in &source.steps {
        let Some(truth) = step.truth else { continue };
        for o in &step.observations {
            if let Some(l) = landmarks.get(&o.id) {
                // `error` is `predicted ⊟ z`; the noise is its negative.
                let e = -model.error(&model.measure(&truth, l), &o.z);
                out.push((e.x, e.y));
            }
        }
    }
    Ok(out)
}

/// Odometry residuals `u ⊟ between(x_{k−1}, x_k)` at the true poses, with the step index.
fn odometry_residuals(source: &Source) -> Vec<(usize, Vector3<f64>)> {
    source
        .steps
        .windows(2)
        .enumerate()
        .filter_map(|(k, w)| {
            let (a, b, u) = (w[0].truth?, w[1].truth?, w[1].odometry?);
            let t = a.between(&b);
            Some((
                k + 1,
                Vector3::new(u.x - t.x, u.y - t.y, wrap_angle(u.z - t.z)),
            ))
        })
        .collect()
}

/// Fits every noise parameter `config` uses to `source`, whose steps must carry their
/// truth. For MRCLAM, `reload` builds the dataset's steps again with other
/// `(dataset.sigma_v, dataset.sigma_omega)`, to read back how the odometry covariance
/// depends on them.
pub fn calibrate(
    config: &Config,
    source: &Source,
    robust: bool,
    reload: &mut dyn FnMut(f64, f64) -> crate::Result<Source>,
) -> crate::Result<Calibration> {
    if !source.steps.iter().any(|s| s.truth.is_some()) {
        return Err(CalibrateError::NoTruth("no true poses").into());
    }
    let obs = observation_residuals(config, source)?;
    let firsts: Vec<f64> = obs.iter().map(|r| r.0).collect();
    let seconds: Vec<f64> = obs.iter().map(|r| r.1).collect();
    let s = &config.sensor;
    let mut fits = match s.model {
        SensorModel::Xy => {
            let both: Vec<f64> = firsts.iter().chain(&seconds).copied().collect();
            vec![fit_scalar(
                "sensor.noise_sigma",
                "m",
                s.noise_sigma,
                &both,
                robust,
            )?]
        }
        SensorModel::RangeBearing => vec![
            fit_scalar("sensor.range_sigma", "m", s.range_sigma, &firsts, robust)?,
            fit_scalar(
                "sensor.bearing_sigma",
                "rad",
                s.bearing_sigma,
                &seconds,
                robust,
            )?,
        ],
    };
    if config.odometry.enabled {
        let odo = odometry_residuals(source);
        match &config.dataset {
            Some(d) if d.kind == DatasetKind::Mrclam => {
                fits.extend(fit_mrclam_odometry(&odo, d, robust, reload)?);
            }
            _ => {
                const KEYS: [(&str, &str); 3] = [
                    ("odometry.sigma[0]", "m"),
                    ("odometry.sigma[1]", "m"),
                    ("odometry.sigma[2]", "rad"),
                ];
                for (i, (key, unit)) in KEYS.into_iter().enumerate() {
                    let r: Vec<f64> = odo.iter().map(|(_, e)| e[i]).collect();
                    fits.push(fit_scalar(key, unit, config.odometry.sigma[i], &r, robust)?);
                }
            }
        }
    }
    Ok(Calibration { robust, fits })
}

/// The odometry covariance of each step of `source` (from its square-root information).
fn covariances(source: &Source) -> HashMap<usize, Matrix3<f64>> {
    source
        .steps
        .iter()
        .filter_map(|s| {
            let l = s.odometry_sqrt_info?;
            Some((s.index, (l.transpose() * l).try_inverse()?))
        })
        .collect()
}

/// One odometry step: its residual `e` and its covariance's parts `(A, B, F)`.
type OdometryPart = (Vector3<f64>, Matrix3<f64>, Matrix3<f64>, Matrix3<f64>);

/// `(σ_v, σ_ω)` of MRCLAM's odometry by maximum likelihood over `Σₖ = σ_v² Aₖ + σ_ω² Bₖ + F`,
/// in `x = (ln σ_v, ln σ_ω)`, with a 95 % interval from the likelihood's curvature.
fn fit_mrclam_odometry(
    odo: &[(usize, Vector3<f64>)],
    d: &crate::config::DatasetConfig,
    robust: bool,
    reload: &mut dyn FnMut(f64, f64) -> crate::Result<Source>,
) -> crate::Result<Vec<Fit>> {
    let parts = odometry_parts(odo, reload)?;
    let start = [d.sigma_v.ln(), d.sigma_omega.ln()];
    let (x, kept) = fit_log_sigmas(&parts, start, robust);
    let cov = log_sigma_covariance(&kept, x);
    let z = chi2_quantile(CONFIDENCE, 1.0).sqrt();
    let fit = |i: usize, key: &'static str, unit: &'static str, configured: f64| {
        let sigma = x[i].exp();
        let half = z * cov[(i, i)].max(0.0).sqrt();
        Fit {
            key,
            unit,
            configured,
            sigma,
            lower: sigma * (-half).exp(),
            upper: sigma * half.exp(),
            used: kept.len(),
            rejected: parts.len() - kept.len(),
        }
    };
    Ok(vec![
        fit(0, "dataset.sigma_v", "m/s", d.sigma_v),
        fit(1, "dataset.sigma_omega", "rad/s", d.sigma_omega),
    ])
}

/// Each odometry step's residual with its covariance split as `Σ = σ_v² A + σ_ω² B + F`,
/// read off three reloads of the source: `Σ(1, 1) = A + B + F`, `Σ(2, 1) = 4A + B + F`,
/// `Σ(1, 2) = A + 4B + F`. Too few steps is an error.
fn odometry_parts(
    odo: &[(usize, Vector3<f64>)],
    reload: &mut dyn FnMut(f64, f64) -> crate::Result<Source>,
) -> crate::Result<Vec<OdometryPart>> {
    let s11 = covariances(&reload(1.0, 1.0)?);
    let s21 = covariances(&reload(2.0, 1.0)?);
    let s12 = covariances(&reload(1.0, 2.0)?);
    let mut parts: Vec<OdometryPart> = Vec::new();
    for (k, e) in odo {
        let (Some(a11), Some(a21), Some(a12)) = (s11.get(k), s21.get(k), s12.get(k)) else {
            continue;
        };
        let a = (a21 - a11) / 3.0;
        let b = (a12 - a11) / 3.0;
        let f = a11 - a - b;
        parts.push((*e, a, b, f));
    }
    if parts.len() < MIN_RESIDUALS {
        return Err(CalibrateError::TooFew {
            key: "dataset.sigma_v",
            count: parts.len(),
            min: MIN_RESIDUALS,
        }
        .into());
    }
    Ok(parts)
}

/// The log-likelihood (up to a constant) of the residuals of `parts` at `x = (ln σ_v,
/// ln σ_ω)`: `−½ Σₖ (ln det Σₖ + eₖᵀ Σₖ⁻¹ eₖ)`; −∞ where a `Σₖ` is not positive definite.
fn odometry_loglik(parts: &[OdometryPart], x: [f64; 2]) -> f64 {
    let (v2, w2) = ((2.0 * x[0]).exp(), (2.0 * x[1]).exp());
    let mut sum = 0.0;
    for (e, a, b, f) in parts {
        let cov = a * v2 + b * w2 + f;
        let Some(ch) = cov.cholesky() else {
            return f64::NEG_INFINITY;
        };
        let logdet = 2.0 * ch.l().diagonal().iter().map(|x| x.ln()).sum::<f64>();
        sum -= 0.5 * (logdet + e.dot(&ch.solve(e)));
    }
    sum
}

/// The maximum-likelihood `x = (ln σ_v, ln σ_ω)` from `start`, and the parts it was fitted
/// to. When `robust`, steps whose χ² (3 dof) at the fit exceeds the gate are dropped and the
/// fit repeated until the kept set settles; the result is then inflated by the truncation
/// factor κ that the gate takes off the variance.
fn fit_log_sigmas(
    parts: &[OdometryPart],
    start: [f64; 2],
    robust: bool,
) -> ([f64; 2], Vec<OdometryPart>) {
    let gate = chi2_quantile(GATE, 3.0);
    let kappa = truncation(3.0, gate);
    let mut x = start;
    let mut kept = parts.to_vec();
    for _ in 0..if robust { 20 } else { 1 } {
        x = maximise(|x| odometry_loglik(&kept, x), x);
        if !robust {
            break;
        }
        // The gate at the fitted model, inflated back by the truncation factor.
        let (v2, w2) = ((2.0 * x[0]).exp() / kappa, (2.0 * x[1]).exp() / kappa);
        let next: Vec<_> = parts
            .iter()
            .filter(|(e, a, b, f)| {
                (a * v2 + b * w2 + f)
                    .cholesky()
                    .is_some_and(|ch| e.dot(&ch.solve(e)) <= gate)
            })
            .cloned()
            .collect();
        let settled = next.len() == kept.len();
        kept = next;
        if settled {
            break;
        }
    }
    if robust {
        // The truncated residuals underestimate the variance by κ.
        x = [x[0] - 0.5 * kappa.ln(), x[1] - 0.5 * kappa.ln()];
    }
    (x, kept)
}

/// The covariance of `x = (ln σ_v, ln σ_ω)`: the inverse Fisher information, from the
/// log-likelihood's curvature at `x` by central differences (NaN where it is singular).
fn log_sigma_covariance(kept: &[OdometryPart], x: [f64; 2]) -> nalgebra::Matrix2<f64> {
    let h = 1e-3;
    let f0 = odometry_loglik(kept, x);
    let second = |i: usize, j: usize| {
        let at = |di: f64, dj: f64| {
            let mut y = x;
            y[i] += di;
            y[j] += dj;
            odometry_loglik(kept, y)
        };
        if i == j {
            (at(h, 0.0) - 2.0 * f0 + at(-h, 0.0)) / (h * h)
        } else {
            (at(h, h) - at(h, -h) - at(-h, h) + at(-h, -h)) / (4.0 * h * h)
        }
    };
    let info =
        nalgebra::Matrix2::new(second(0, 0), second(0, 1), second(1, 0), second(1, 1)) * -1.0;
    info.try_inverse()
        .unwrap_or(nalgebra::Matrix2::repeat(f64::NAN))
}

/// Maximises a smooth function of two variables from `x` by a compass search: steps along
/// each axis, halved when none improves, down to 1e-7.
fn maximise(f: impl Fn([f64; 2]) -> f64, mut x: [f64; 2]) -> [f64; 2] {
    let mut best = f(x);
    let mut step = 0.5;
    while step > 1e-7 {
        let mut moved = false;
        for i in 0..2 {
            for s in [step, -step] {
                let mut y = x;
                y[i] += s;
                let v = f(y);
                if v > best {
                    (best, x, moved) = (v, y, true);
                }
            }
        }
        if !moved {
            step *= 0.5;
        }
    }
    x
}

impl Calibration {
    /// The fitted values as TOML to paste into the experiment, each key under its table,
    /// with the configured value, the interval and the residual counts as comments.
    pub fn toml(&self) -> String {
        let mut out = String::new();
        let mut tables: Vec<(&str, Vec<&Fit>)> = Vec::new();
        for f in &self.fits {
            let table = f.key.split('.').next().unwrap_or("");
            match tables.iter_mut().find(|(t, _)| *t == table) {
                Some((_, fits)) => fits.push(f),
                None => tables.push((table, vec![f])),
            }
        }
        for (i, (table, fits)) in tables.iter().enumerate() {
            if i > 0 {
                out.push('\n');
            }
            let _ = writeln!(out, "[{table}]");
            let mut odometry: Option<[f64; 3]> = None;
            for f in fits {
                let name = &f.key[table.len() + 1..];
                let _ = writeln!(
                    out,
                    "# {}: {:.6} {} (95 % [{:.6}, {:.6}]; {} residuals{}; was {})",
                    f.key,
                    f.sigma,
                    f.unit,
                    f.lower,
                    f.upper,
                    f.used,
                    if self.robust {
                        format!(", {} outside the gate", f.rejected)
                    } else {
                        String::new()
                    },
                    f.configured
                );
                if let Some(i) = name
                    .strip_prefix("sigma[")
                    .and_then(|r| r.strip_suffix(']'))
                {
                    if let Ok(i) = i.parse::<usize>() {
                        odometry.get_or_insert([f64::NAN; 3])[i.min(2)] = f.sigma;
                    }
                } else {
                    let _ = writeln!(out, "{name} = {}", sig(f.sigma));
                }
            }
            if let Some(s) = odometry {
                let _ = writeln!(out, "sigma = [{}, {}, {}]", sig(s[0]), sig(s[1]), sig(s[2]));
            }
        }
        out
    }
}

/// A value with four significant digits.
fn sig(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (3 - v.abs().log10().floor() as i32).max(0) as usize;
    format!("{v:.digits$}")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Experiment;
    use std::path::Path;

    fn no_reload(_: f64, _: f64) -> crate::Result<Source> {
        unreachable!("a simulation is not reloaded")
    }

    fn fitted(text: &str, steps: usize, robust: bool) -> (Config, Calibration) {
        let mut e = Experiment::from_str(Path::new("experiments/x.toml"), text).unwrap();
        e.config.motion.steps = steps;
        let source = crate::sim::simulate(&e.config);
        let c = calibrate(&e.config, &source, robust, &mut no_reload).unwrap();
        (e.config, c)
    }

    /// The odometry experiment (x/y sensing, odometry, process noise), and its
    /// range-bearing version.
    const ODOMETRY: &str = include_str!("../experiments/odometry.toml");

    fn range_bearing() -> String {
        ODOMETRY.replace(
            "noise_sigma = 0.05   #",
            "model = \"range_bearing\"\nrange_sigma = 0.07\nbearing_sigma = 0.02\n#",
        )
    }

    fn check(c: &Calibration, key: &str, truth: f64) {
        let f = c.fits.iter().find(|f| f.key == key).unwrap();
        let rel = (f.sigma / truth - 1.0).abs();
        assert!(rel < 0.05, "{key}: {} vs {truth}", f.sigma);
        assert!(f.lower < f.sigma && f.sigma < f.upper, "{f:?}");
    }

    #[test]
    fn recovers_the_simulated_noise_for_both_sensor_models_and_the_odometry() {
        for robust in [false, true] {
            let (config, c) = fitted(ODOMETRY, 400, robust);
            check(&c, "sensor.noise_sigma", config.sensor.noise_sigma);
            for (i, key) in [
                "odometry.sigma[0]",
                "odometry.sigma[1]",
                "odometry.sigma[2]",
            ]
            .into_iter()
            .enumerate()
            {
                check(&c, key, config.odometry.sigma[i]);
            }
            let (_, c) = fitted(&range_bearing(), 400, robust);
            check(&c, "sensor.range_sigma", 0.07);
            check(&c, "sensor.bearing_sigma", 0.02);
            assert_eq!(c.fits.len(), 5, "{c:?}");
        }
    }

    #[test]
    fn the_robust_fit_ignores_gross_outliers() {
        let mut e = Experiment::from_str(Path::new("x.toml"), ODOMETRY).unwrap();
        e.config.motion.steps = 200;
        let mut source = crate::sim::simulate(&e.config);
        // One observation in fifty off by a metre.
        let mut n = 0;
        for step in &mut source.steps {
            for o in &mut step.observations {
                n += 1;
                if n % 50 == 0 {
                    o.z.x += 1.0;
                }
            }
        }
        let plain = calibrate(&e.config, &source, false, &mut no_reload).unwrap();
        let robust = calibrate(&e.config, &source, true, &mut no_reload).unwrap();
        assert!(plain.fits[0].sigma > 1.5 * 0.05, "{:?}", plain.fits[0]);
        check(&robust, "sensor.noise_sigma", 0.05);
        assert!(robust.fits[0].rejected >= n / 100, "{:?}", robust.fits[0]);
    }

    #[test]
    fn the_toml_sets_exactly_the_keys_the_experiment_uses() {
        let (_, c) = fitted(ODOMETRY, 50, false);
        let table: toml::Table = toml::from_str(&c.toml()).unwrap();
        assert_eq!(table.len(), 2, "{table:?}");
        assert!(table["sensor"].get("noise_sigma").is_some());
        let sigma = table["odometry"]["sigma"].as_array().unwrap();
        assert_eq!(sigma.len(), 3);
        assert!(sigma.iter().all(|v| v.as_float().is_some_and(|x| x > 0.0)));
        // Pasted into the experiment, the values parse and validate.
        let mut text = ODOMETRY.to_string();
        text = text.replace(
            "noise_sigma = 0.05",
            &format!("noise_sigma = {}", table["sensor"]["noise_sigma"]),
        );
        assert!(Experiment::from_str(Path::new("x.toml"), &text).is_ok());
    }

    #[test]
    fn sources_without_truth_are_refused() {
        let e = Experiment::from_str(Path::new("x.toml"), ODOMETRY).unwrap();
        let mut source = crate::sim::simulate(&e.config);
        for s in &mut source.steps {
            s.truth = None;
        }
        let err = calibrate(&e.config, &source, false, &mut no_reload).unwrap_err();
        assert!(err.to_string().contains("no ground truth"), "{err}");
    }
}
