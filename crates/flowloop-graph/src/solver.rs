//! Levenberg-Marquardt and Gauss-Newton on the pose manifold with sparse Cholesky.
//!
//! The cost is `Σ_e ρ_e(‖r_e‖²) + Σ_p ‖r_p‖²` with `r_e` the whitened tangent error
//! ([`Weighting::FullInformation`], the g2o χ²) or the SE-Sync chordal residual
//! ([`Weighting::Isotropic`], so the cost *is* the SE-Sync objective). Each iteration assembles
//! `H = Σ JᵀWJ`, `g = Σ JᵀWr` (edge Jacobians in parallel with rayon, then scattered into the
//! block pattern), solves `(H + λ diag H) δ = −g` with faer's sparse Cholesky (symbolic analysis
//! kept across iterations and across solves with the same pattern) and retracts
//! `x ← x · exp(δ)`. λ follows Nielsen's rule (gain ratio ρ: `λ ← λ·max(1/3, 1 − (2ρ − 1)³)` on
//! success, `λ ← λ·ν, ν ← 2ν` on failure).

use super::PoseGraphError;
use super::graph::{EdgeId, EdgeKind, PoseGraph, min_max_eigen};
use super::robust::{GncParams, Robust, RobustKernel};
use super::sparse::{BlockPattern, OffDiagSlot, SparseCholesky};
use super::variable::{PoseVariable, ResidualJacobians};
use flowloop_geometry::na;
use rayon::prelude::*;
use std::time::Instant;

/// Which residual the solver minimises.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Weighting {
    /// SE-Sync's isotropic weights on the tangent error: precision `τ` on the translation error
    /// and `2κ` on the rotation-vector error (`κ`, `τ` from each information matrix, see the
    /// [module docs](super)). `‖t_j − t_i − R_i t̃‖²` is exactly SE-Sync's translation term and
    /// `2κθ²` agrees with `κ‖R_j − R_i R̃‖²_F = 4κ(1 − cos θ)` to `O(θ⁴)`, so this reaches the
    /// published SE-Sync optima (to about 1e-7 relative) with Gauss-Newton's quadratic
    /// convergence. SE(2)/SE(3) only. This is the weighting GTSAM used in the SE-Sync paper.
    #[default]
    Isotropic,
    /// SE-Sync's chordal residual itself: the cost *is* the SE-Sync objective, so its minimiser is
    /// exact, but Gauss-Newton converges only linearly on it (measured: ~35 iterations on
    /// sphere2500 against 5), so use it to polish an [`Weighting::Isotropic`] solution.
    Chordal,
    /// The tangent error whitened by the full information matrix (g2o χ²).
    FullInformation,
}

/// Step strategy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Method {
    /// Levenberg-Marquardt with Marquardt scaling.
    #[default]
    LevenbergMarquardt,
    /// Gauss-Newton (λ = 0; falls back to damping only if the system is singular or the step
    /// increases the cost).
    GaussNewton,
}

/// Solver settings.
#[derive(Clone, Copy, Debug)]
pub struct SolverParams {
    /// Residual model.
    pub weighting: Weighting,
    /// Step strategy.
    pub method: Method,
    /// Most outer iterations (linearisations).
    pub max_iterations: usize,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub relative_tolerance: f64,
    /// Stop when the cost falls below this.
    pub absolute_tolerance: f64,
    /// Initial λ (relative to the diagonal of `H`).
    pub initial_lambda: f64,
    /// Robust treatment of loop edges.
    pub robust: Robust,
    /// After a robust solve, drop the rejected loop edges and re-solve the rest by least squares:
    /// this removes the small pull a redescending kernel still leaves the rejected edges, and the
    /// down-weighting it applies to accepted loops with large (but inlier) residuals.
    pub refine_without_rejected: bool,
    /// A robust edge is rejected when its final squared residual exceeds this; `None` uses the
    /// kernel's own threshold `c²`.
    pub rejection_threshold: Option<f64>,
}

impl Default for SolverParams {
    fn default() -> Self {
        Self {
            weighting: Weighting::Isotropic,
            method: Method::LevenbergMarquardt,
            max_iterations: 100,
            relative_tolerance: 1e-5,
            absolute_tolerance: 1e-12,
            initial_lambda: 1e-12,
            robust: Robust::None,
            refine_without_rejected: true,
            rejection_threshold: None,
        }
    }
}

/// What an [`Observer`] sees after each iteration.
#[derive(Clone, Copy, Debug)]
pub struct IterationEvent {
    /// Outer iteration (linearisation) count so far.
    pub iteration: usize,
    /// Cost after the iteration.
    pub cost: f64,
    /// λ after the iteration.
    pub lambda: f64,
    /// Whether the step was accepted.
    pub accepted: bool,
    /// The GNC control parameter, if GNC is running.
    pub gnc_mu: Option<f64>,
}

/// A per-iteration hook (for visualisation or logging); every method defaults to a no-op.
pub trait Observer<V> {
    /// Called after every outer iteration with the current estimates (indexed like
    /// [`PoseGraph::node_ids`]).
    fn on_iteration(&mut self, _event: &IterationEvent, _poses: &[V]) {}
}

/// The observer that does nothing.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoObserver;

impl<V> Observer<V> for NoObserver {}

/// Outcome of a solve.
#[derive(Clone, Debug)]
pub struct SolveReport {
    /// Cost (the minimised one, robust if a kernel is on) before.
    pub initial_cost: f64,
    /// Cost after (without the rejected edges if they were dropped and the graph re-solved).
    pub final_cost: f64,
    /// Outer iterations (linearisations), all GNC stages included.
    pub iterations: usize,
    /// Cholesky factorisations (rejected LM steps included).
    pub factorizations: usize,
    /// Wall time of the solve in seconds.
    pub seconds: f64,
    /// Seconds spent in symbolic analysis (zero when a cached pattern was reused).
    pub symbolic_seconds: f64,
    /// Whether a tolerance was met (rather than the iteration limit).
    pub converged: bool,
    /// Entries of the Cholesky factor (fill-in of the chosen ordering).
    pub factor_nonzeros: usize,
    /// Loop edges whose final squared residual exceeds the robust threshold, sorted.
    pub rejected_edges: Vec<EdgeId>,
    /// Final IRLS weight of every edge (1 for non-robust edges, 0 for dropped ones).
    pub edge_weights: Vec<f64>,
}

struct PEdge<V, const D: usize> {
    i: usize,
    j: usize,
    vi: Option<usize>,
    vj: Option<usize>,
    z: V,
    /// `Lᵀ` with `Λ = L Lᵀ`.
    sqrt_info: na::SMatrix<f64, D, D>,
    kappa: f64,
    tau: f64,
    robust: bool,
    /// False once the edge has been rejected and dropped.
    active: bool,
    slot: Option<OffDiagSlot>,
}

struct PPrior<V, const D: usize> {
    j: usize,
    vj: usize,
    z: V,
    sqrt_info: na::SMatrix<f64, D, D>,
}

struct Lin<const D: usize> {
    s: f64,
    hii: na::SMatrix<f64, D, D>,
    hij: na::SMatrix<f64, D, D>,
    hjj: na::SMatrix<f64, D, D>,
    gi: na::SVector<f64, D>,
    gj: na::SVector<f64, D>,
}

/// Upper-triangular `Lᵀ` of the Cholesky factor of an information matrix.
pub(crate) fn sqrt_information<const D: usize>(
    info: &na::SMatrix<f64, D, D>,
) -> Option<na::SMatrix<f64, D, D>> {
    Some(info.cholesky()?.l().transpose())
}

/// `diag(√τ ×d, √(2κ) × (D − d))` with `d` the translation dimension.
fn isotropic_sqrt_information<const D: usize>(
    d: usize,
    kappa: f64,
    tau: f64,
) -> na::SMatrix<f64, D, D> {
    let mut w = na::SMatrix::<f64, D, D>::zeros();
    for k in 0..D {
        w[(k, k)] = if k < d {
            tau.sqrt()
        } else {
            (2.0 * kappa).sqrt()
        };
    }
    w
}

fn normal_blocks<const D: usize>(rj: &ResidualJacobians<D>, w: f64) -> Lin<D> {
    // Fixed-size products: the D-row case (tangent errors) and the zero-padded 12-row case
    // (chordal residuals) both avoid nalgebra's dynamic-size fallback.
    if rj.rows == D {
        let r = rj.residual.fixed_rows::<D>(0);
        let ji = rj.jac_from.fixed_rows::<D>(0);
        let jj = rj.jac_to.fixed_rows::<D>(0);
        let jit = ji.transpose();
        let jjt = jj.transpose();
        Lin {
            s: r.norm_squared(),
            hii: (jit * ji) * w,
            hij: (jit * jj) * w,
            hjj: (jjt * jj) * w,
            gi: (jit * r) * w,
            gj: (jjt * r) * w,
        }
    } else {
        let jit = rj.jac_from.transpose();
        let jjt = rj.jac_to.transpose();
        Lin {
            s: rj.residual.norm_squared(),
            hii: (jit * rj.jac_from) * w,
            hij: (jit * rj.jac_to) * w,
            hjj: (jjt * rj.jac_to) * w,
            gi: (jit * rj.residual) * w,
            gj: (jjt * rj.residual) * w,
        }
    }
}

/// The current kernel: fixed, a GNC stage, or none.
#[derive(Clone, Copy)]
enum Kernel {
    None,
    Fixed(RobustKernel),
    Gnc { mu: f64, c2: f64 },
}

impl Kernel {
    fn cost(&self, s: f64) -> f64 {
        match *self {
            Kernel::None => s,
            Kernel::Fixed(k) => k.cost(s),
            Kernel::Gnc { mu, c2 } => RobustKernel::GemanMcClure(mu * c2).cost(s),
        }
    }
    fn weight(&self, s: f64) -> f64 {
        match *self {
            Kernel::None => 1.0,
            Kernel::Fixed(k) => k.weight(s),
            Kernel::Gnc { mu, c2 } => RobustKernel::GemanMcClure(mu * c2).weight(s),
        }
    }
}

struct Problem<V, const D: usize> {
    edges: Vec<PEdge<V, D>>,
    priors: Vec<PPrior<V, D>>,
    var_of_node: Vec<Option<usize>>,
    nvars: usize,
    weighting: Weighting,
}

impl<V: PoseVariable<D>, const D: usize> Problem<V, D> {
    fn new(graph: &PoseGraph<V, D>, weighting: Weighting) -> Result<Self, PoseGraphError> {
        let id = V::identity();
        if weighting != Weighting::FullInformation
            && V::chordal_residual(&id, &id, &id, 1.0, 1.0).is_none()
        {
            return Err(PoseGraphError::Unsupported(format!(
                "the isotropic (SE-Sync) weighting is defined for SE(2) and SE(3), not {}",
                V::NAME
            )));
        }
        graph.check_connected()?;
        let fixed = graph.effective_fixed();
        let mut var_of_node = vec![None; graph.num_nodes()];
        let mut nvars = 0;
        for (n, f) in fixed.iter().enumerate() {
            if !f {
                var_of_node[n] = Some(nvars);
                nvars += 1;
            }
        }
        let mut edges = Vec::with_capacity(graph.num_edges());
        for (e, &(i, j)) in graph.edges().iter().zip(graph.edge_indices()) {
            let (kappa, tau) = V::isotropic_weights(&e.information).unwrap_or((0.0, 0.0));
            let sqrt_info = if weighting == Weighting::Isotropic {
                isotropic_sqrt_information::<D>(V::ROT_DIM, kappa, tau)
            } else {
                sqrt_information(&e.information).ok_or_else(|| {
                    PoseGraphError::NotPositiveDefinite {
                        what: format!("edge {} -> {}", e.from, e.to),
                        min_eigenvalue: min_max_eigen(&e.information).0,
                    }
                })?
            };
            edges.push(PEdge {
                i,
                j,
                vi: var_of_node[i],
                vj: var_of_node[j],
                z: e.measurement,
                sqrt_info,
                kappa,
                tau,
                robust: e.kind == EdgeKind::Loop,
                active: true,
                slot: None,
            });
        }
        let mut priors = Vec::new();
        for p in graph.priors() {
            let j = graph.node_index(p.node)?;
            if let Some(vj) = var_of_node[j] {
                let sqrt_info = sqrt_information(&p.information).ok_or_else(|| {
                    PoseGraphError::NotPositiveDefinite {
                        what: format!("prior on node {}", p.node),
                        min_eigenvalue: min_max_eigen(&p.information).0,
                    }
                })?;
                priors.push(PPrior {
                    j,
                    vj,
                    z: p.measurement,
                    sqrt_info,
                });
            }
        }
        Ok(Self {
            edges,
            priors,
            var_of_node,
            nvars,
            weighting,
        })
    }

    fn pattern(&self) -> BlockPattern {
        BlockPattern::new(
            self.nvars,
            D,
            self.edges.iter().filter_map(|e| Some((e.vi?, e.vj?))),
        )
    }

    fn assign_slots(&mut self, p: &BlockPattern) {
        for e in &mut self.edges {
            e.slot = match (e.vi, e.vj) {
                (Some(a), Some(b)) => p.slot(a, b),
                _ => None,
            };
        }
    }

    fn edge_residual(&self, e: &PEdge<V, D>, x: &[V]) -> ResidualJacobians<D> {
        let (xi, xj) = (&x[e.i], &x[e.j]);
        if self.weighting == Weighting::Chordal
            && let Some(r) = V::chordal_residual(xi, xj, &e.z, e.kappa, e.tau)
        {
            return r;
        }
        let mut r = V::between_error(xi, xj, &e.z);
        r.whiten(&e.sqrt_info);
        r
    }

    fn prior_residual(&self, p: &PPrior<V, D>, x: &[V]) -> ResidualJacobians<D> {
        let mut r = V::between_error(&V::identity(), &x[p.j], &p.z);
        r.whiten(&p.sqrt_info);
        r
    }

    /// Squared residual of every edge.
    fn edge_costs(&self, x: &[V]) -> Vec<f64> {
        self.edges
            .par_iter()
            .map(|e| {
                let r = self.edge_residual(e, x);
                r.residual.rows(0, r.rows).norm_squared()
            })
            .collect()
    }

    fn cost(&self, x: &[V], k: Kernel) -> f64 {
        // Collected, then summed in edge order: the order of a parallel sum (and so its last
        // bits) depends on the scheduling, and one bit can flip an accept / reject of the
        // Levenberg-Marquardt step, which made identical runs end differently.
        let costs: Vec<f64> = self
            .edges
            .par_iter()
            .map(|e| {
                if !e.active {
                    return 0.0;
                }
                let r = self.edge_residual(e, x);
                let s = r.residual.rows(0, r.rows).norm_squared();
                if e.robust { k.cost(s) } else { s }
            })
            .collect();
        let e: f64 = costs.iter().sum();
        let p: f64 = self
            .priors
            .iter()
            .map(|p| {
                let r = self.prior_residual(p, x);
                r.residual.rows(0, r.rows).norm_squared()
            })
            .sum();
        e + p
    }

    /// Assembles `H` (lower values) and `g`; returns the cost at `x`.
    fn linearize(
        &self,
        x: &[V],
        k: Kernel,
        p: &BlockPattern,
        values: &mut [f64],
        g: &mut [f64],
    ) -> f64 {
        let lins: Vec<(Lin<D>, f64)> = self
            .edges
            .par_iter()
            .map(|e| {
                let r = self.edge_residual(e, x);
                let s = r.residual.rows(0, r.rows).norm_squared();
                let (w, c) = if !e.active {
                    (0.0, 0.0)
                } else if e.robust {
                    (k.weight(s), k.cost(s))
                } else {
                    (1.0, s)
                };
                (normal_blocks(&r, w), c)
            })
            .collect();
        values.iter_mut().for_each(|v| *v = 0.0);
        g.iter_mut().for_each(|v| *v = 0.0);
        let mut cost = 0.0;
        for (e, (l, c)) in self.edges.iter().zip(&lins) {
            cost += c;
            if let Some(a) = e.vi {
                p.add_diag(values, a, |r, c| l.hii[(r, c)]);
                for r in 0..D {
                    g[a * D + r] += l.gi[r];
                }
            }
            if let Some(b) = e.vj {
                p.add_diag(values, b, |r, c| l.hjj[(r, c)]);
                for r in 0..D {
                    g[b * D + r] += l.gj[r];
                }
            }
            if let (Some(a), Some(b), Some(s)) = (e.vi, e.vj, e.slot) {
                if a > b {
                    // Block (a, b) = J_aᵀ J_b = hij.
                    p.add_offdiag(values, s, |r, c| l.hij[(r, c)]);
                } else {
                    // Block (b, a) = J_bᵀ J_a = hijᵀ.
                    p.add_offdiag(values, s, |r, c| l.hij[(c, r)]);
                }
            }
        }
        for pr in &self.priors {
            let r = self.prior_residual(pr, x);
            let l = normal_blocks(&r, 1.0);
            cost += l.s;
            p.add_diag(values, pr.vj, |r, c| l.hjj[(r, c)]);
            for r in 0..D {
                g[pr.vj * D + r] += l.gj[r];
            }
        }
        cost
    }

    fn retract(&self, x: &[V], delta: &[f64]) -> Vec<V> {
        x.par_iter()
            .enumerate()
            .map(|(n, xi)| match self.var_of_node[n] {
                Some(v) => {
                    let d = na::SVector::<f64, D>::from_column_slice(&delta[v * D..(v + 1) * D]);
                    xi.retract(&d)
                }
                None => *xi,
            })
            .collect()
    }
}

/// Cached symbolic analysis, reused while the sparsity pattern stays the same.
struct Cache {
    pattern: BlockPattern,
    chol: SparseCholesky,
}

/// A reusable solver: keeps the symbolic Cholesky analysis of the last pattern, so re-solving a
/// graph whose pattern did not change (new measurements on existing node pairs, re-weighting,
/// new initial values) skips it. Adding nodes or new node pairs changes the fill-reducing
/// ordering, so the analysis is redone (measured in `benches/pgo_incremental.rs`).
pub struct Solver {
    /// Settings used by [`Solver::solve`].
    pub params: SolverParams,
    cache: Option<Cache>,
}

impl Solver {
    /// A solver with the given settings.
    pub fn new(params: SolverParams) -> Self {
        Self {
            params,
            cache: None,
        }
    }

    /// Optimises the graph's estimates in place.
    ///
    /// # Errors
    /// [`PoseGraphError::Disconnected`], [`PoseGraphError::Unsupported`] (isotropic weighting on
    /// Sim(3)), [`PoseGraphError::Singular`] if no damping makes the system positive definite,
    /// [`PoseGraphError::NonFinite`] if the cost is not finite.
    pub fn solve<V: PoseVariable<D>, const D: usize>(
        &mut self,
        graph: &mut PoseGraph<V, D>,
        observer: &mut dyn Observer<V>,
    ) -> Result<SolveReport, PoseGraphError> {
        let t0 = Instant::now();
        let params = self.params;
        let mut prob = Problem::new(graph, params.weighting)?;
        let pattern = prob.pattern();
        let mut symbolic_seconds = 0.0;
        let reuse = self.cache.as_ref().is_some_and(|c| {
            c.pattern.bs == pattern.bs
                && c.pattern.col_ptr == pattern.col_ptr
                && c.pattern.row_idx == pattern.row_idx
        });
        if !reuse {
            let ts = Instant::now();
            let chol = SparseCholesky::new(&pattern).map_err(PoseGraphError::Singular)?;
            symbolic_seconds = ts.elapsed().as_secs_f64();
            self.cache = Some(Cache { pattern, chol });
        }
        let Some(cache) = self.cache.as_mut() else {
            return Err(PoseGraphError::Singular("no factorisation".into()));
        };
        prob.assign_slots(&cache.pattern);

        let mut x = graph.poses().to_vec();
        let mut stats = Stats::default();
        let (initial_cost, final_kernel, converged) = match params.robust {
            Robust::None => {
                let (c0, _, conv) = run_lm(
                    &prob,
                    cache,
                    &mut x,
                    Kernel::None,
                    &params,
                    usize::MAX,
                    None,
                    &mut stats,
                    observer,
                )?;
                (c0, Kernel::None, conv)
            }
            Robust::Kernel(k) => {
                let (c0, _, conv) = run_lm(
                    &prob,
                    cache,
                    &mut x,
                    Kernel::Fixed(k),
                    &params,
                    usize::MAX,
                    None,
                    &mut stats,
                    observer,
                )?;
                (c0, Kernel::Fixed(k), conv)
            }
            Robust::Gnc(gp) => run_gnc(&prob, cache, &mut x, &gp, &params, &mut stats, observer)?,
        };
        let final_cost = prob.cost(&x, final_kernel);
        let costs = prob.edge_costs(&x);
        let threshold = match params.robust {
            Robust::None => f64::INFINITY,
            Robust::Kernel(k) => params.rejection_threshold.unwrap_or(k.threshold()),
            Robust::Gnc(g) => params.rejection_threshold.unwrap_or(g.threshold),
        };
        let mut rejected = Vec::new();
        let mut weights = Vec::with_capacity(costs.len());
        for (n, (e, &s)) in prob.edges.iter().zip(&costs).enumerate() {
            if e.robust {
                weights.push(final_kernel.weight(s));
                if s > threshold {
                    rejected.push(EdgeId(n));
                }
            } else {
                weights.push(1.0);
            }
        }
        let mut converged = converged;
        let mut final_cost = final_cost;
        if params.refine_without_rejected && params.robust != Robust::None {
            for r in &rejected {
                prob.edges[r.0].active = false;
            }
            let (_, c, conv) = run_lm(
                &prob,
                cache,
                &mut x,
                Kernel::None,
                &params,
                usize::MAX,
                None,
                &mut stats,
                observer,
            )?;
            final_cost = c;
            converged = conv;
            for (w, e) in weights.iter_mut().zip(&prob.edges) {
                if !e.active {
                    *w = 0.0;
                }
            }
        }
        graph.poses_mut().copy_from_slice(&x);
        Ok(SolveReport {
            initial_cost,
            final_cost,
            iterations: stats.iterations,
            factorizations: stats.factorizations,
            seconds: t0.elapsed().as_secs_f64(),
            symbolic_seconds,
            converged,
            factor_nonzeros: cache.chol.factor_nnz(),
            rejected_edges: rejected,
            edge_weights: weights,
        })
    }
}

/// Optimises `graph` once with `params` (no observer, no cache).
///
/// # Errors
/// As [`Solver::solve`].
pub fn optimize<V: PoseVariable<D>, const D: usize>(
    graph: &mut PoseGraph<V, D>,
    params: &SolverParams,
) -> Result<SolveReport, PoseGraphError> {
    Solver::new(*params).solve(graph, &mut NoObserver)
}

#[derive(Default)]
struct Stats {
    iterations: usize,
    factorizations: usize,
}

/// Levenberg-Marquardt (or Gauss-Newton) with kernel `k` from `x`; at most `max_iter`
/// linearisations. Returns (initial cost, final cost, converged).
#[allow(clippy::too_many_arguments)]
fn run_lm<V: PoseVariable<D>, const D: usize>(
    prob: &Problem<V, D>,
    cache: &mut Cache,
    x: &mut Vec<V>,
    k: Kernel,
    params: &SolverParams,
    max_iter: usize,
    gnc_mu: Option<f64>,
    stats: &mut Stats,
    observer: &mut dyn Observer<V>,
) -> Result<(f64, f64, bool), PoseGraphError> {
    let p = &cache.pattern;
    let n = p.dim();
    let mut values = vec![0.0; p.nnz()];
    let mut damped = vec![0.0; p.nnz()];
    let mut g = vec![0.0; n];
    let mut delta = vec![0.0; n];
    let mut hd = vec![0.0; n];
    let gauss_newton = params.method == Method::GaussNewton;
    let mut lambda = if gauss_newton {
        0.0
    } else {
        params.initial_lambda
    };
    let mut nu = 2.0;
    let mut cost = prob.cost(x, k);
    if !cost.is_finite() {
        return Err(PoseGraphError::NonFinite("initial cost".into()));
    }
    let initial = cost;
    if n == 0 {
        return Ok((initial, cost, true));
    }
    let limit = max_iter.min(params.max_iterations);
    let mut it = 0;
    let mut converged = false;
    while it < limit {
        if cost <= params.absolute_tolerance {
            converged = true;
            break;
        }
        it += 1;
        stats.iterations += 1;
        prob.linearize(x, k, p, &mut values, &mut g);
        let mut accepted = false;
        let mut stop = false;
        loop {
            damped.copy_from_slice(&values);
            for c in 0..n {
                let d = values[p.diag_pos(c)];
                damped[p.diag_pos(c)] += lambda * d.clamp(1e-6, 1e32);
            }
            stats.factorizations += 1;
            if cache.chol.factorize(p, &damped).is_err() {
                lambda = if lambda == 0.0 { 1e-6 } else { lambda * nu };
                nu *= 2.0;
                if lambda > 1e16 {
                    return Err(PoseGraphError::Singular(
                        "the normal equations are not positive definite for any damping".into(),
                    ));
                }
                continue;
            }
            for (d, gi) in delta.iter_mut().zip(&g) {
                *d = -gi;
            }
            cache.chol.solve_in_place(&mut delta);
            let x_new = prob.retract(x, &delta);
            let cost_new = prob.cost(&x_new, k);
            // Predicted decrease of ‖r + Jδ‖²: −2gᵀδ − δᵀHδ.
            p.sym_mul(&values, &delta, &mut hd);
            let gd: f64 = g.iter().zip(&delta).map(|(a, b)| a * b).sum();
            let dhd: f64 = hd.iter().zip(&delta).map(|(a, b)| a * b).sum();
            let predicted = -2.0 * gd - dhd;
            let actual = cost - cost_new;
            if cost_new.is_finite() && actual >= 0.0 {
                let rho = if predicted > 0.0 {
                    actual / predicted
                } else {
                    1.0
                };
                if !gauss_newton {
                    lambda *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                    lambda = lambda.max(1e-12);
                }
                nu = 2.0;
                *x = x_new;
                let old = cost;
                cost = cost_new;
                accepted = true;
                if actual <= params.relative_tolerance * old {
                    stop = true;
                }
                break;
            }
            lambda = if lambda == 0.0 {
                params.initial_lambda.max(1e-9)
            } else {
                lambda * nu
            };
            nu *= 2.0;
            if lambda > 1e12 {
                // No decrease possible at this linearisation: at a (local) minimum.
                stop = true;
                break;
            }
        }
        observer.on_iteration(
            &IterationEvent {
                iteration: stats.iterations,
                cost,
                lambda,
                accepted,
                gnc_mu,
            },
            x,
        );
        if stop {
            converged = true;
            break;
        }
    }
    Ok((initial, cost, converged))
}

/// Graduated non-convexity: Geman-McClure surrogate stages with decreasing μ, warm-started.
fn run_gnc<V: PoseVariable<D>, const D: usize>(
    prob: &Problem<V, D>,
    cache: &mut Cache,
    x: &mut Vec<V>,
    gp: &GncParams,
    params: &SolverParams,
    stats: &mut Stats,
    observer: &mut dyn Observer<V>,
) -> Result<(f64, Kernel, bool), PoseGraphError> {
    let c2 = gp.threshold;
    // Stage 0: least squares, then μ from the largest robust residual.
    let (c0, _, _) = run_lm(
        prob,
        cache,
        x,
        Kernel::None,
        params,
        gp.inner_iterations,
        None,
        stats,
        observer,
    )?;
    let costs = prob.edge_costs(x);
    let smax = prob
        .edges
        .iter()
        .zip(&costs)
        .filter(|(e, _)| e.robust)
        .map(|(_, &s)| s)
        .fold(0.0, f64::max);
    let mut mu = (2.0 * smax / c2).max(1.0);
    let step = gp.mu_step.max(1.0 + 1e-3);
    loop {
        let last = mu <= 1.0;
        let k = Kernel::Gnc {
            mu: mu.max(1.0),
            c2,
        };
        let max_iter = if last {
            usize::MAX
        } else {
            gp.inner_iterations
        };
        let (_, _, conv) = run_lm(
            prob,
            cache,
            x,
            k,
            params,
            max_iter,
            Some(mu.max(1.0)),
            stats,
            observer,
        )?;
        if last {
            return Ok((c0, k, conv));
        }
        mu /= step;
    }
}

/// Re-plays the graph as a stream: nodes in insertion order, `batch` at a time, each new node
/// composed from its first edge to an earlier node, and every edge added once both its nodes
/// exist; after each batch the growing graph is re-solved warm-started with `params` (the
/// streaming pipeline's pattern). A loop closure is then judged against an estimate that has
/// drifted only since the previous batch, which keeps robust kernels in the right basin on
/// graphs whose odometry drifts far (Manhattan). The full graph's estimates are replaced by the
/// result; the report is the final solve's, with iterations and seconds summed over all solves.
///
/// # Errors
/// As [`Solver::solve`]; [`PoseGraphError::Disconnected`] if a node has no edge to an earlier one.
pub fn solve_incrementally<V: PoseVariable<D>, const D: usize>(
    graph: &mut PoseGraph<V, D>,
    params: &SolverParams,
    batch: usize,
) -> Result<SolveReport, PoseGraphError> {
    let t0 = Instant::now();
    let n = graph.num_nodes();
    let batch = batch.max(1);
    let fixed = graph.effective_fixed();
    // Edges by the later of their two nodes.
    let mut by_last: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (k, &(i, j)) in graph.edge_indices().iter().enumerate() {
        by_last[i.max(j)].push(k);
    }
    let mut sub = PoseGraph::<V, D>::new();
    let mut solver = Solver::new(*params);
    let mut iterations = 0;
    let mut factorizations = 0;
    let mut last: Option<SolveReport> = None;
    let mut sub_edge_of = vec![usize::MAX; graph.num_edges()];
    for node in 0..n {
        let id = graph.node_ids()[node];
        let pose = if node == 0 || fixed[node] {
            graph.poses()[node]
        } else {
            let mut p = None;
            for &k in &by_last[node] {
                let (i, j) = graph.edge_indices()[k];
                let e = &graph.edges()[k];
                let (other, forward) = if j == node { (i, true) } else { (j, false) };
                if other < node {
                    let base = *sub.pose(graph.node_ids()[other])?;
                    p = Some(if forward {
                        base.compose(&e.measurement)
                    } else {
                        base.compose(&e.measurement.inverse())
                    });
                    break;
                }
            }
            p.ok_or(PoseGraphError::Disconnected {
                components: 2,
                node: id,
            })?
        };
        sub.add_node(id, pose)?;
        if fixed[node] {
            sub.set_fixed(id, true)?;
        }
        for &k in &by_last[node] {
            sub_edge_of[k] = sub.add_edge(graph.edges()[k])?.0;
        }
        if (node + 1) % batch == 0 || node + 1 == n {
            if node + 1 == n {
                for p in graph.priors() {
                    sub.add_prior(*p)?;
                }
            }
            let rep = solver.solve(&mut sub, &mut NoObserver)?;
            iterations += rep.iterations;
            factorizations += rep.factorizations;
            last = Some(rep);
        }
    }
    let mut rep = last.ok_or(PoseGraphError::Empty)?;
    graph.poses_mut().copy_from_slice(sub.poses());
    // Map the sub-graph's edge ids back to the graph's.
    let mut back = vec![0usize; graph.num_edges()];
    for (k, &s) in sub_edge_of.iter().enumerate() {
        back[s] = k;
    }
    let mut rejected: Vec<EdgeId> = rep
        .rejected_edges
        .iter()
        .map(|e| EdgeId(back[e.0]))
        .collect();
    rejected.sort();
    let mut weights = vec![1.0; graph.num_edges()];
    for (s, w) in rep.edge_weights.iter().enumerate() {
        weights[back[s]] = *w;
    }
    rep.rejected_edges = rejected;
    rep.edge_weights = weights;
    rep.iterations = iterations;
    rep.factorizations = factorizations;
    rep.seconds = t0.elapsed().as_secs_f64();
    Ok(rep)
}
