//! Chi-square quantiles and consistency bounds.
//!
//! An estimator is *consistent* when its reported covariance matches its actual errors.
//! The standard test is the normalised estimation error squared (NEES): for an
//! `n`-dimensional error `e = x̂ ⊟ x` with reported covariance `P`,
//!
//! ```text
//! ε = eᵀ P⁻¹ e,    and if e ~ N(0, P) then ε ~ χ²ₙ  (mean n).
//! ```
//!
//! One NEES sample is too noisy to judge anything, so it is averaged over `N` independent
//! Monte-Carlo runs (ANEES). The runs are independent, so the sum of their NEES values is
//! again chi-square, with `N·n` degrees of freedom:
//!
//! ```text
//! ε̄ = (1/N) Σᵢ εᵢ,    N·ε̄ ~ χ²_{N·n}.
//! ```
//!
//! A consistent estimator therefore keeps `ε̄` inside the two-sided region of confidence `c`
//!
//! ```text
//! [ χ²_{N·n}((1 − c)/2) / N ,  χ²_{N·n}((1 + c)/2) / N ]
//! ```
//!
//! (for 3 dof, 100 runs and c = 0.95: about `[2.54, 3.50]`). Above the region the estimator
//! is overconfident (its covariance is too small); below it, it is conservative.
//!
//! The χ² distribution and the regularised incomplete gamma function come from `statrs`;
//! its quantile is refined here by Newton's method on the log of the smaller tail
//! ([`chi2_quantile`] says why). [`MeanStd`] accumulates the per-step statistics.

use statrs::distribution::{ChiSquared, Continuous, ContinuousCDF, Gamma};

/// Iteration cap of the quantile's refinement: from `statrs`' answer it takes one to three
/// steps; from the mean, where that answer is unusable, a few more.
const QUANTILE_MAX_STEPS: usize = 50;

/// Relative change of the quantile at which its refinement stops.
const QUANTILE_TOL: f64 = 4.0 * f64::EPSILON;

/// Regularised lower incomplete gamma `P(a, x) = γ(a, x) / Γ(a) = (1/Γ(a)) ∫₀ˣ tᵃ⁻¹ e⁻ᵗ dt`,
/// the CDF of a Gamma(a, 1) variable (`statrs`).
///
/// `P(a, 0) = 0`, `P(a, ∞) = 1`; NaN for `a ≤ 0`, an infinite `a`, `x < 0` or NaN arguments.
pub fn gamma_p(a: f64, x: f64) -> f64 {
    if x.is_nan() || x < 0.0 || !a.is_finite() {
        return f64::NAN;
    }
    Gamma::new(a, 1.0).map_or(f64::NAN, |g| g.cdf(x))
}

/// Quantile (inverse CDF) of the chi-square distribution: the `x` with `P(χ²_dof ≤ x) = p`,
/// for `0 < p < 1` and a finite `dof > 0` (which may be fractional).
///
/// `statrs`' own inverse stops its Newton iteration at a step of 1e-9 in absolute terms, and
/// its density overflows for a few hundred dof. Measured against 40-digit values (statrs
/// 0.19.1): 2.1e-10 relative off at the median of χ²₄, 6.8e-10 at p = 1 − 1e-9 with 250
/// dof, and a small quantile (p = 1e-10 with 1 dof, 1.6e-20) came back as about 1e-9. So its
/// answer is the starting point of Newton's method on the log of the smaller tail against
/// `t = ln x`:
///
/// ```text
/// g(t) = ln F(eᵗ) − ln p,   g′(t) = x f(x) / F(x)           (p ≤ ½)
/// g(t) = ln Q(eᵗ) − ln(1 − p),   g′(t) = −x f(x) / Q(x)     (p > ½, Q = 1 − F)
/// ```
///
/// with `F`, `Q` and the density `f` from `statrs`. Both logs are concave in `t` (the χ²
/// density is log-concave in `t`), so the iteration converges without a bracket, and on the
/// log scale a tiny lower quantile (`F ≈ c·x^{dof/2}`) is one step. Taking the smaller tail
/// keeps upper quantiles free of `1 − p` rounding inside the CDF. The result agrees with
/// 40-digit values to a few 1e-15 relative (the table in the tests), and with the
/// hand-written inversion this replaced to 4e-12 relative over 1–7.5·10⁶ dof.
///
/// `p = 0` gives 0 and `p = 1` gives `+∞`; `p` outside `[0, 1]`, `dof ≤ 0`, an infinite `dof`
/// or NaN give NaN.
pub fn chi2_quantile(p: f64, dof: f64) -> f64 {
    if p.is_nan() || !(0.0..=1.0).contains(&p) || !dof.is_finite() {
        return f64::NAN;
    }
    let Ok(chi2) = ChiSquared::new(dof) else {
        return f64::NAN;
    };
    if p == 0.0 {
        return 0.0;
    }
    if p == 1.0 {
        return f64::INFINITY;
    }
    let start = chi2.inverse_cdf(p);
    let x = if start.is_finite() && start > 0.0 {
        start
    } else {
        dof
    };
    refine_quantile(&chi2, p, x)
}

/// Newton's method on the log of the smaller tail of `chi2` against `ln x`, from `x`
/// (see [`chi2_quantile`]).
fn refine_quantile(chi2: &ChiSquared, p: f64, mut x: f64) -> f64 {
    let upper = p > 0.5;
    // Exact for p in [½, 1] (Sterbenz).
    let target = if upper { (1.0 - p).ln() } else { p.ln() };
    for _ in 0..QUANTILE_MAX_STEPS {
        let ln_tail = if upper { chi2.sf(x) } else { chi2.cdf(x) }.ln();
        // x f(x) / tail in logs: the density alone overflows for a few hundred dof.
        let slope = (x.ln() + chi2.ln_pdf(x) - ln_tail).exp();
        let residual = ln_tail - target;
        // Step in t = ln x: Δt = −g/g′, with g′ = ±slope.
        let dt = if upper {
            residual / slope
        } else {
            -residual / slope
        };
        if !dt.is_finite() {
            break;
        }
        x *= dt.exp();
        if dt.abs() <= QUANTILE_TOL {
            break;
        }
    }
    x
}

/// Two-sided confidence bounds of the average NEES (ANEES) over `runs` independent runs of a
/// `dof`-dimensional error:
/// `[χ²_{runs·dof}((1−c)/2) / runs, χ²_{runs·dof}((1+c)/2) / runs]`, e.g. dof 3, runs 100,
/// c 0.95 → about [2.54, 3.50].
///
/// This is the region a consistent estimator's ANEES falls in with probability `c` (see the
/// module documentation). Never panics: for `runs == 0`, `dof == 0`, or a confidence outside
/// `[0, 1]` (or NaN) it returns `(NaN, NaN)`; `c = 1` gives `(0, ∞)`.
pub fn anees_bounds(dof: usize, runs: usize, confidence: f64) -> (f64, f64) {
    if runs == 0 || dof == 0 || !(0.0..=1.0).contains(&confidence) {
        return (f64::NAN, f64::NAN);
    }
    let runs = runs as f64;
    // In floating point, so that huge products cannot overflow.
    let total_dof = dof as f64 * runs;
    (
        chi2_quantile(0.5 * (1.0 - confidence), total_dof) / runs,
        chi2_quantile(0.5 * (1.0 + confidence), total_dof) / runs,
    )
}

/// Running mean and (sample) standard deviation (Welford), also usable for NaN-free merges.
///
/// Welford's update keeps the mean and `m2 = Σ (xᵢ − x̄)²` without ever forming `Σ xᵢ²`, so it
/// does not lose precision on data with a large offset. Two accumulators combine exactly with
/// [`MeanStd::merge`] (Chan et al.'s pairwise formula); an empty accumulator stores a zero mean
/// internally, so merging with or into an empty one never produces NaN. Non-finite samples do
/// propagate into the mean and deviation.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MeanStd {
    count: usize,
    mean: f64,
    /// Sum of squared deviations from the current mean.
    m2: f64,
}

impl MeanStd {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one sample.
    pub fn push(&mut self, x: f64) {
        self.count += 1;
        let delta = x - self.mean;
        self.mean += delta / self.count as f64;
        self.m2 += delta * (x - self.mean);
    }

    #[cfg(test)]
    /// Adds all samples of `other`, as if they had been pushed here:
    /// with `δ = x̄_b − x̄_a`, `x̄ = x̄_a + δ·n_b/n` and `m2 = m2_a + m2_b + δ²·n_a·n_b/n`.
    pub fn merge(&mut self, other: &Self) {
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = *other;
            return;
        }
        let (na, nb) = (self.count as f64, other.count as f64);
        let n = na + nb;
        let delta = other.mean - self.mean;
        self.count += other.count;
        self.mean += delta * nb / n;
        self.m2 += other.m2 + delta * delta * na * nb / n;
    }

    /// Number of samples.
    pub fn count(&self) -> usize {
        self.count
    }

    /// Sample mean; NaN if empty.
    pub fn mean(&self) -> f64 {
        if self.count == 0 {
            f64::NAN
        } else {
            self.mean
        }
    }

    /// Sample variance `m2 / (n − 1)`; 0 for one sample, NaN if empty.
    pub fn variance(&self) -> f64 {
        match self.count {
            0 => f64::NAN,
            1 => 0.0,
            n => self.m2 / (n - 1) as f64,
        }
    }

    /// Sample standard deviation (Bessel-corrected); 0 for one sample, NaN if empty.
    pub fn std(&self) -> f64 {
        self.variance().sqrt()
    }
}

impl Extend<f64> for MeanStd {
    fn extend<I: IntoIterator<Item = f64>>(&mut self, iter: I) {
        for x in iter {
            self.push(x);
        }
    }
}

impl FromIterator<f64> for MeanStd {
    fn from_iter<I: IntoIterator<Item = f64>>(iter: I) -> Self {
        let mut acc = Self::new();
        acc.extend(iter);
        acc
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Asserts `|actual − expected| ≤ tol · max(|expected|, tiny)`.
    #[track_caller]
    fn assert_rel(actual: f64, expected: f64, tol: f64) {
        let scale = expected.abs().max(f64::MIN_POSITIVE);
        assert!(
            (actual - expected).abs() <= tol * scale,
            "actual {actual:e}, expected {expected:e}, rel err {:e} > {tol:e}",
            (actual - expected).abs() / scale
        );
    }

    /// The χ² CDF, from `statrs`, to check quantiles against the definition.
    fn chi2_cdf(x: f64, dof: f64) -> f64 {
        ChiSquared::new(dof).unwrap().cdf(x)
    }

    /// The χ² upper tail `1 − F`, from `statrs`.
    fn chi2_sf(x: f64, dof: f64) -> f64 {
        ChiSquared::new(dof).unwrap().sf(x)
    }

    #[track_caller]
    fn assert_abs(actual: f64, expected: f64, tol: f64) {
        assert!(
            (actual - expected).abs() <= tol,
            "actual {actual:e}, expected {expected:e}, abs err {:e} > {tol:e}",
            (actual - expected).abs()
        );
    }

    #[test]
    fn gamma_p_edge_cases() {
        for a in [0.1, 0.5, 1.0, 3.0, 150.0] {
            assert_eq!(gamma_p(a, 0.0), 0.0);
            assert_eq!(gamma_p(a, f64::INFINITY), 1.0);
            assert_eq!(gamma_p(a, 1e4), 1.0);
        }
        assert!(gamma_p(0.5, 50.0) > 1.0 - 1e-15);
        assert!(gamma_p(3.0, 1e-300) < 1e-300);
        assert!(gamma_p(0.0, 1.0).is_nan());
        assert!(gamma_p(-1.0, 1.0).is_nan());
        assert!(gamma_p(1.0, -1.0).is_nan());
        assert!(gamma_p(f64::NAN, 1.0).is_nan());
        assert!(gamma_p(1.0, f64::NAN).is_nan());
    }

    #[test]
    fn gamma_p_closed_forms() {
        for i in 0..100 {
            let x = 0.01 + 0.37 * i as f64;
            // a = 1: exponential distribution.
            assert_rel(gamma_p(1.0, x), -(-x).exp_m1(), 1e-13);
            // Integer a: Q(n, x) = e⁻ˣ Σ_{k<n} xᵏ / k!.
            let n = 5;
            let (mut term, mut sum) = (1.0, 1.0);
            for k in 1..n {
                term *= x / k as f64;
                sum += term;
            }
            let q = (-x).exp() * sum;
            assert_abs(gamma_p(n as f64, x), 1.0 - q, 1e-13);
        }
    }

    #[test]
    fn gamma_p_reference_values() {
        // From 40-digit arithmetic, below, at and above the bulk.
        assert_rel(gamma_p(7.5, 3.0), 0.020_252_253_282_186_635, 1e-12);
        assert_rel(gamma_p(7.5, 8.5), 0.681_135_594_547_685_2, 1e-12);
        assert_rel(gamma_p(150.0, 160.0), 0.795_626_188_234_322_4, 1e-12);
        assert_rel(gamma_p(0.1, 1e-5), 0.332_398_405_040_503_3, 1e-12);
        // Far below the bulk of a large shape: P ≈ xᵃ / Γ(a + 1) is well conditioned
        // (relative condition number ≈ a) and keeps its digits (statrs: 1e-13 at a = 50).
        assert_rel(gamma_p(10.0, 0.011), 7.076_541_451_380_748e-27, 1e-12);
        assert_rel(gamma_p(50.0, 0.051), 7.476_862_900_071_27e-130, 1e-12);
        assert_rel(gamma_p(40.0, 2.0), 1.917_158_341_594_273_5e-37, 1e-12);
    }

    #[test]
    fn chi2_quantile_tabulated_values() {
        // (p, dof, quantile): tables, confirmed in 40-digit arithmetic.
        let table = [
            (0.95, 1.0, 3.841_459),
            (0.95, 2.0, 5.991_465),
            (0.95, 3.0, 7.814_728),
            (0.025, 3.0, 0.215_795_3),
            (0.975, 3.0, 9.348_404),
            (0.5, 10.0, 9.341_818),
            (0.975, 100.0, 129.561_2),
            (0.025, 300.0, 253.912_3),
            (0.975, 300.0, 349.874_5),
        ];
        for (p, dof, expected) in table {
            let x = chi2_quantile(p, dof);
            assert_rel(x, expected, 1e-6);
            // And against the definition.
            assert_abs(chi2_cdf(x, dof), p, 1e-12);
        }
    }

    #[test]
    fn chi2_quantile_high_precision_values() {
        // (p, dof, quantile) from 40-digit arithmetic.
        let table = [
            (0.95, 1.0, 3.841_458_820_694_124),
            (0.025, 3.0, 0.215_795_282_623_897_9),
            (0.975, 300.0, 349.874_468_829_915_3),
            (1e-10, 1.0, 1.570_796_326_794_897e-20),
            (0.999_999, 1.0, 23.928_126_976_934_83),
            (0.3, 0.5, 0.010_982_604_948_550_97),
            (0.5, 1000.0, 999.333_412_403_381),
            (1.0 - 1e-9, 250.0, 408.217_575_547_313),
        ];
        for (p, dof, expected) in table {
            assert_rel(chi2_quantile(p, dof), expected, 1e-10);
        }
    }

    #[test]
    fn chi2_quantile_inverts_cdf() {
        let ps = [
            1e-12,
            1e-6,
            0.001,
            0.025,
            0.2,
            0.5,
            0.8,
            0.975,
            0.999,
            1.0 - 1e-9,
        ];
        for dof in [0.3, 1.0, 2.0, 3.0, 7.5, 30.0, 150.0, 3000.0] {
            for p in ps {
                let x = chi2_quantile(p, dof);
                assert!(x.is_finite() && x > 0.0, "quantile({p}, {dof}) = {x}");
                let tail_err = if p > 0.5 {
                    chi2_sf(x, dof) - (1.0 - p)
                } else {
                    chi2_cdf(x, dof) - p
                };
                let tail = p.min(1.0 - p);
                assert!(
                    tail_err.abs() <= 1e-11 * tail,
                    "dof {dof}, p {p}: tail err {tail_err:e}"
                );
            }
        }
    }

    #[test]
    fn chi2_quantile_two_dof_closed_form() {
        // 2 dof: x = −2 ln(1 − p).
        for p in [1e-15, 1e-8, 0.01, 0.3, 0.5, 0.9, 0.999, 1.0 - 1e-12] {
            assert_rel(chi2_quantile(p, 2.0), -2.0 * (-p).ln_1p(), 1e-10);
        }
    }

    #[test]
    fn chi2_quantile_is_monotone() {
        for dof in [0.5, 1.0, 3.0, 20.0, 300.0] {
            let mut previous = 0.0;
            for i in 1..200 {
                let x = chi2_quantile(i as f64 / 200.0, dof);
                assert!(
                    x > previous,
                    "not increasing in p at dof {dof}, p {}",
                    i as f64 / 200.0
                );
                previous = x;
            }
        }
        // Increasing in dof at fixed p.
        for p in [0.025, 0.5, 0.975] {
            let mut previous = 0.0;
            for dof in 1..=60 {
                let x = chi2_quantile(p, dof as f64);
                assert!(x > previous, "not increasing in dof at p {p}, dof {dof}");
                previous = x;
            }
        }
    }

    #[test]
    fn chi2_quantile_edge_cases() {
        assert_eq!(chi2_quantile(0.0, 3.0), 0.0);
        assert_eq!(chi2_quantile(1.0, 3.0), f64::INFINITY);
        for (p, dof) in [
            (-0.1, 3.0),
            (1.1, 3.0),
            (f64::NAN, 3.0),
            (0.5, 0.0),
            (0.5, -2.0),
            (0.5, f64::NAN),
        ] {
            assert!(chi2_quantile(p, dof).is_nan(), "quantile({p}, {dof})");
        }
        // Far tails stay finite and ordered.
        let tiny = chi2_quantile(1e-300, 1.0);
        assert!((0.0..1e-100).contains(&tiny));
        let huge = chi2_quantile(1.0 - f64::EPSILON, 1.0);
        assert!(huge.is_finite() && huge > 60.0);
    }

    /// Rounds to two decimals, as an integer count of hundredths.
    fn hundredths(x: f64) -> i64 {
        (x * 100.0).round() as i64
    }

    #[test]
    fn anees_bounds_match_definition() {
        let (lo, hi) = anees_bounds(3, 100, 0.95);
        assert_eq!((hundredths(lo), hundredths(hi)), (254, 350));
        assert_rel(lo, chi2_quantile(0.025, 300.0) / 100.0, 1e-14);
        assert_rel(hi, chi2_quantile(0.975, 300.0) / 100.0, 1e-14);
        assert_abs(chi2_cdf(100.0 * lo, 300.0), 0.025, 1e-12);
        assert_abs(chi2_cdf(100.0 * hi, 300.0), 0.975, 1e-12);

        let (lo, hi) = anees_bounds(3, 50, 0.95);
        assert_eq!((hundredths(lo), hundredths(hi)), (236, 372));
        assert_abs(chi2_cdf(50.0 * lo, 150.0), 0.025, 1e-12);
        assert_abs(chi2_cdf(50.0 * hi, 150.0), 0.975, 1e-12);

        // One run is just the NEES region itself.
        let (lo, hi) = anees_bounds(3, 1, 0.95);
        assert_rel(lo, 0.215_795_3, 1e-6);
        assert_rel(hi, 9.348_404, 1e-6);
    }

    #[test]
    fn anees_bounds_shrink_around_dof() {
        for dof in [1, 2, 3, 6] {
            let mut previous_width = f64::INFINITY;
            for runs in [1, 2, 5, 10, 50, 100, 1000, 10_000] {
                let (lo, hi) = anees_bounds(dof, runs, 0.95);
                assert!(
                    lo < dof as f64 && (dof as f64) < hi,
                    "{dof} dof, {runs} runs: [{lo}, {hi}]"
                );
                assert!(hi - lo < previous_width);
                previous_width = hi - lo;
            }
        }
        // Wider for higher confidence.
        let (lo90, hi90) = anees_bounds(3, 100, 0.90);
        let (lo99, hi99) = anees_bounds(3, 100, 0.99);
        assert!(lo99 < lo90 && hi90 < hi99);
    }

    #[test]
    fn anees_bounds_degenerate_inputs() {
        for (dof, runs, c) in [
            (3, 0, 0.95),
            (0, 10, 0.95),
            (3, 10, 1.5),
            (3, 10, -0.1),
            (3, 10, f64::NAN),
        ] {
            let (lo, hi) = anees_bounds(dof, runs, c);
            assert!(
                lo.is_nan() && hi.is_nan(),
                "anees_bounds({dof}, {runs}, {c})"
            );
        }
        assert_eq!(anees_bounds(3, 10, 1.0), (0.0, f64::INFINITY));
        let (lo, hi) = anees_bounds(3, 10, 0.0);
        assert_eq!(lo, hi);
        assert_rel(lo, chi2_quantile(0.5, 30.0) / 10.0, 1e-15);
        // Many runs: the normal approximation ε̄ ≈ dof ± z·√(2·dof/runs), z = 1.959964.
        let (lo, hi) = anees_bounds(3, 1_000_000, 0.95);
        let half_width = 1.959_964 * (6e-6f64).sqrt();
        assert_abs(lo, 3.0 - half_width, 1e-5);
        assert_abs(hi, 3.0 + half_width, 1e-5);
    }

    /// Mean and sample standard deviation by the textbook two-pass formula.
    fn two_pass(data: &[f64]) -> (f64, f64) {
        let n = data.len() as f64;
        let mean = data.iter().sum::<f64>() / n;
        let ss: f64 = data.iter().map(|x| (x - mean).powi(2)).sum();
        (mean, (ss / (n - 1.0)).sqrt())
    }

    fn sample_data(len: usize, offset: f64) -> Vec<f64> {
        (0..len)
            .map(|i| {
                let i = i as f64;
                offset + 3.0 * (0.7 * i).sin() + 0.5 * (1.3 * i).cos() * (i % 7.0)
            })
            .collect()
    }

    #[test]
    fn mean_std_matches_two_pass() {
        for (len, offset) in [(2, 0.0), (17, -4.0), (1000, 0.0), (1000, 1e9)] {
            let data = sample_data(len, offset);
            let acc: MeanStd = data.iter().copied().collect();
            let (mean, std) = two_pass(&data);
            assert_eq!(acc.count(), len);
            assert_rel(acc.mean(), mean, 1e-14);
            assert_rel(acc.std(), std, 1e-9);
            assert_rel(acc.variance(), std * std, 1e-9);
        }
    }

    #[test]
    fn mean_std_small_counts() {
        let empty = MeanStd::new();
        assert_eq!(empty.count(), 0);
        assert!(empty.mean().is_nan());
        assert!(empty.std().is_nan());

        let mut one = MeanStd::default();
        one.push(4.25);
        assert_eq!(one.count(), 1);
        assert_eq!(one.mean(), 4.25);
        assert_eq!(one.std(), 0.0);

        let two: MeanStd = [1.0, 3.0].into_iter().collect();
        assert_eq!(two.mean(), 2.0);
        assert_rel(two.std(), 2f64.sqrt(), 1e-15);
    }

    #[test]
    fn mean_std_merge_equals_pushing_everything() {
        let data = sample_data(500, 1e6);
        let whole: MeanStd = data.iter().copied().collect();
        for split in [0, 1, 137, 499, 500] {
            let mut left: MeanStd = data[..split].iter().copied().collect();
            let right: MeanStd = data[split..].iter().copied().collect();
            left.merge(&right);
            assert_eq!(left.count(), whole.count());
            assert_rel(left.mean(), whole.mean(), 1e-14);
            assert_rel(left.std(), whole.std(), 1e-9);
        }

        // Merging empties never creates NaN.
        let mut acc = MeanStd::new();
        acc.merge(&MeanStd::new());
        assert_eq!(acc, MeanStd::new());
        acc.merge(&whole);
        assert_eq!(acc, whole);
        acc.merge(&MeanStd::new());
        assert_eq!(acc, whole);
    }
}
