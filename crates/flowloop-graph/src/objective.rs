//! Objectives evaluated at the graph's current estimates: the SE-Sync objective and the g2o χ².

use super::graph::PoseGraph;
use super::solver::sqrt_information;
use super::variable::PoseVariable;
use rayon::prelude::*;

/// The SE-Sync objective `F = Σ κ‖R_j − R_i R̃‖²_F + τ‖t_j − t_i − R_i t̃‖²` (no ½) with `κ`, `τ`
/// from each edge's information matrix; `None` for groups where it is not defined (Sim(3)).
/// Priors are not part of it.
pub fn sesync_objective<V: PoseVariable<D>, const D: usize>(
    graph: &PoseGraph<V, D>,
) -> Option<f64> {
    let x = graph.poses();
    graph
        .edges()
        .par_iter()
        .zip(graph.edge_indices().par_iter())
        .map(|(e, &(i, j))| {
            let (kappa, tau) = V::isotropic_weights(&e.information)?;
            let r = V::chordal_residual(&x[i], &x[j], &e.measurement, kappa, tau)?;
            Some(r.residual.rows(0, r.rows).norm_squared())
        })
        .collect::<Option<Vec<f64>>>()
        .map(|v| v.iter().sum())
}

/// The g2o χ²: `Σ eᵀ Λ e` over edges and priors, `e` the tangent error of
/// [`PoseVariable::between_error`] and `Λ` the full information matrix.
pub fn chi2<V: PoseVariable<D>, const D: usize>(graph: &PoseGraph<V, D>) -> f64 {
    let x = graph.poses();
    let edges: f64 = graph
        .edges()
        .par_iter()
        .zip(graph.edge_indices().par_iter())
        .map(|(e, &(i, j))| {
            let r = V::between_error(&x[i], &x[j], &e.measurement);
            let ev = r.residual.fixed_rows::<D>(0);
            (ev.transpose() * e.information * ev)[(0, 0)]
        })
        .collect::<Vec<f64>>()
        .iter()
        .sum();
    let priors: f64 = graph
        .priors()
        .iter()
        .filter_map(|p| {
            let j = graph.node_index(p.node).ok()?;
            let r = V::between_error(&V::identity(), &x[j], &p.measurement);
            let w = sqrt_information(&p.information)?;
            Some((w * r.residual.fixed_rows::<D>(0)).norm_squared())
        })
        .sum();
    edges + priors
}
