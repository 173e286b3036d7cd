//! The solver's inner kernels on one real problem, for `cargo bench --bench kernels`: each
//! runs exactly what a window step runs, so a regression in one shows up as a number.

use super::cholesky::{Cholesky, SymbolicCache};
use super::factors::{Factor, Key, LinearizationPoints, States};
use super::linearize::{normal_equations_fej, Ordering};
use super::lm::levenberg_marquardt_fej;
use super::marginalize::marginalize_fej;
use super::normal_equations::{NormalEquations, Workspace};
use super::problem::{Problem, Values};
use crate::config::LmConfig;
use nalgebra::DMatrix;
use std::collections::BTreeSet;

/// A window's problem as the back-end holds it before it shrinks: the states, every factor,
/// the fixed states, the first-estimate points, and what the shrink removes.
pub struct Kernels {
    states: States,
    factors: Vec<Factor>,
    fixed: BTreeSet<Key>,
    points: LinearizationPoints,
    remove: BTreeSet<Key>,
    latest: Key,
}

impl Kernels {
    pub(crate) fn new(
        states: States,
        factors: Vec<Factor>,
        fixed: BTreeSet<Key>,
        points: LinearizationPoints,
        remove: BTreeSet<Key>,
        latest: Key,
    ) -> Self {
        Self {
            states,
            factors,
            fixed,
            points,
            remove,
            latest,
        }
    }

    fn refs(&self) -> Vec<&Factor> {
        self.factors.iter().collect()
    }

    /// Poses, landmarks and factors of the problem.
    pub fn size(&self) -> (usize, usize, usize) {
        (
            self.states.poses.len(),
            self.states.landmarks.len(),
            self.factors.len(),
        )
    }

    /// The normal equations at the current values.
    pub fn normal_equations(&self) -> NormalEquations {
        let refs = self.refs();
        let ordering = Ordering::new(&refs, &self.fixed);
        normal_equations_fej(&self.states, &refs, &ordering, &self.points)
    }

    /// Compile the problem as each step's LM does once: slots, factor offsets, ordering.
    pub fn compile(&self) -> usize {
        let refs = self.refs();
        let (problem, _) = Problem::new(&self.states, &refs, &self.fixed, &self.points);
        problem.new_normal_equations().gradient().len()
    }

    /// The compiled problem with its values and normal equations, for timing the
    /// linearisation each LM iteration runs ([`Linearizer::run`]).
    pub fn linearizer(&self) -> Linearizer<'_> {
        let refs = self.refs();
        let (problem, values) = Problem::new(&self.states, &refs, &self.fixed, &self.points);
        let ne = problem.new_normal_equations();
        Linearizer {
            problem,
            values,
            ne,
        }
    }

    /// The Schur complement of the landmarks: the reduced system of `ne` at damping `mu`.
    pub fn schur(ne: &NormalEquations, mu: f64) -> Option<DMatrix<f64>> {
        ne.reduced_system(mu)
    }

    /// Cholesky factorisation of a reduced system; returns whether it succeeded.
    pub fn factorize(reduced: &DMatrix<f64>) -> bool {
        Cholesky::dense(reduced).is_some()
    }

    /// One damped solve (Schur complement, factorisation, back-substitution); returns `‖δ‖`.
    pub fn solve(ne: &NormalEquations, mu: f64) -> Option<f64> {
        ne.solve_damped(mu, &mut SymbolicCache::default())
            .map(|d| d.norm())
    }

    /// Damped solves of `ne` into one kept workspace, as every LM iteration after a solve's
    /// first runs them ([`RepeatedSolve::run`]).
    pub fn repeated_solve(ne: &NormalEquations) -> RepeatedSolve<'_> {
        RepeatedSolve {
            ne,
            ws: Workspace::default(),
        }
    }

    /// Levenberg–Marquardt on the window from its current values, as a step's solve runs,
    /// for `iterations` iterations exactly (no tolerance ends it earlier); returns the
    /// iterations it ran.
    pub fn lm(&self, iterations: usize) -> usize {
        let mut states = self.states.clone();
        let cfg = LmConfig {
            max_iterations: iterations,
            relative_cost_tolerance: 0.0,
            step_tolerance: 0.0,
            ..LmConfig::default()
        };
        levenberg_marquardt_fej(&mut states, &self.refs(), &self.fixed, &cfg, &self.points)
            .iterations
    }

    /// Marginalise what the shrink removes into a prior; returns the prior's dimension.
    pub fn marginalize(&self) -> usize {
        let touching: Vec<&Factor> = self
            .factors
            .iter()
            .filter(|f| self.remove.iter().any(|&k| f.touches(k)))
            .collect();
        marginalize_fej(&self.states, &touching, &self.remove, &self.points).map_or(0, |p| p.dim())
    }

    /// The latest pose's marginal covariance (3 × 3) from `ne`.
    pub fn covariance(&self, ne: &NormalEquations) -> Option<DMatrix<f64>> {
        let refs = self.refs();
        let ordering = Ordering::new(&refs, &self.fixed);
        let o = *ordering.offsets.get(&self.latest)?;
        ne.covariance_blocks(&[(o, 3)])?.pop()
    }
}

/// Normal equations and the workspace an LM solve keeps across its iterations.
pub struct RepeatedSolve<'a> {
    ne: &'a NormalEquations,
    ws: Workspace,
}

impl RepeatedSolve<'_> {
    /// One damped solve (Schur complement, factorisation, back-substitution) into the
    /// storage the previous one filled; returns `‖δ‖`.
    pub fn run(&mut self, mu: f64) -> Option<f64> {
        self.ne
            .solve_damped_in(mu, &mut self.ws)
            .then(|| self.ws.delta().iter().map(|d| d * d).sum::<f64>().sqrt())
    }
}

/// A compiled problem ready to linearise, as inside the LM loop.
pub struct Linearizer<'a> {
    problem: Problem<'a>,
    values: Values,
    ne: NormalEquations,
}

impl Linearizer<'_> {
    /// Linearise: every factor's residual and Jacobians into `H` and `g` (in place, as an LM
    /// iteration does); returns `‖g‖`.
    pub fn run(&mut self) -> f64 {
        self.problem.normal_equations(&self.values, &mut self.ne);
        self.ne.gradient().norm()
    }

    /// The χ² at the values, as LM evaluates each trial step.
    pub fn chi2(&self) -> f64 {
        self.problem.chi2_with_kinds(&self.values).0
    }
}
