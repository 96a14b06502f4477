//! One call from a g2o graph to an optimised graph with the numbers the CLI prints.

use super::PoseGraphError;
use super::g2o::G2oGraph;
use super::graph::{EdgeId, PoseGraph};
use super::init::{InitMethod, initialize};
use super::objective::{chi2, sesync_objective};
use super::solver::{NoObserver, Observer, Solver, SolverParams};
use super::variable::PoseVariable;
use serde::Serialize;
use std::time::Instant;

/// Numbers of one initialise-and-optimise run.
#[derive(Clone, Debug, Serialize)]
pub struct PgoSummary {
    /// Nodes in the graph.
    pub nodes: usize,
    /// Edges in the graph.
    pub edges: usize,
    /// SE-Sync objective after initialisation (NaN where undefined).
    pub initial_objective: f64,
    /// SE-Sync objective after optimisation.
    pub final_objective: f64,
    /// g2o χ² after initialisation.
    pub initial_chi2: f64,
    /// g2o χ² after optimisation.
    pub chi2: f64,
    /// Solver iterations (linearisations).
    pub iterations: usize,
    /// Initialisation plus optimisation wall time.
    pub seconds: f64,
    /// Initialisation wall time.
    pub init_seconds: f64,
    /// Optimisation wall time.
    pub solve_seconds: f64,
    /// Part of `solve_seconds` spent in the symbolic Cholesky analysis.
    pub symbolic_seconds: f64,
    /// Entries of the Cholesky factor.
    pub factor_nonzeros: usize,
    /// Whether the solver met a tolerance.
    pub converged: bool,
    /// Rejected loop edges as `(from, to)` node ids, in edge order.
    pub rejected_edges: Vec<(u64, u64)>,
    /// Indices of the rejected edges in the graph's edge list.
    pub rejected_edge_indices: Vec<usize>,
}

fn run_typed<V: PoseVariable<D>, const D: usize>(
    graph: &mut PoseGraph<V, D>,
    init: InitMethod,
    params: &SolverParams,
    observer: &mut dyn Observer<V>,
) -> Result<PgoSummary, PoseGraphError> {
    let t0 = Instant::now();
    initialize(graph, init)?;
    let init_seconds = t0.elapsed().as_secs_f64();
    let initial_objective = sesync_objective(graph).unwrap_or(f64::NAN);
    let initial_chi2 = chi2(graph);
    let t1 = Instant::now();
    let report = Solver::new(*params).solve(graph, observer)?;
    let solve_seconds = t1.elapsed().as_secs_f64();
    let rejected: Vec<EdgeId> = report.rejected_edges.clone();
    Ok(PgoSummary {
        nodes: graph.num_nodes(),
        edges: graph.num_edges(),
        initial_objective,
        final_objective: sesync_objective(graph).unwrap_or(f64::NAN),
        initial_chi2,
        chi2: chi2(graph),
        iterations: report.iterations,
        seconds: init_seconds + solve_seconds,
        init_seconds,
        solve_seconds,
        symbolic_seconds: report.symbolic_seconds,
        factor_nonzeros: report.factor_nonzeros,
        converged: report.converged,
        rejected_edges: rejected
            .iter()
            .map(|e| {
                let edge = &graph.edges()[e.0];
                (edge.from.0, edge.to.0)
            })
            .collect(),
        rejected_edge_indices: rejected.iter().map(|e| e.0).collect(),
    })
}

/// Initialises a g2o graph with `init`, optimises it with `params` and returns the objectives,
/// χ², iterations, timings and rejected edges. The graph holds the solution afterwards.
///
/// # Errors
/// Any error of [`initialize`] or [`Solver::solve`].
pub fn optimize_g2o(
    graph: &mut G2oGraph,
    init: InitMethod,
    params: &SolverParams,
) -> Result<PgoSummary, PoseGraphError> {
    match graph {
        G2oGraph::Se2(g) => run_typed(g, init, params, &mut NoObserver),
        G2oGraph::Se3(g) => run_typed(g, init, params, &mut NoObserver),
    }
}
