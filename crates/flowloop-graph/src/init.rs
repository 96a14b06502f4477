//! Initial estimates: chordal relaxation and odometry chaining.
//!
//! **Chordal initialisation** (Carlone et al., ICRA 2015; Martinec & Pajdla 2007), with the
//! SE-Sync weights `κ`, `τ`:
//!
//! 1. Relax `R_i ∈ SO(d)` to any `d x d` matrix and solve the linear least squares
//!    `min Σ κ_ij ‖R_j − R_i R̃_ij‖²_F` with the anchor nodes held. In the unknowns
//!    `Y_i = R_iᵀ` each edge says `Y_j = R̃ᵀ Y_i`, so the normal matrix is a block connection
//!    Laplacian (`κI` on the diagonal blocks, `−κR̃` off the diagonal) shared by the `d` columns.
//! 2. Project each `Y_iᵀ` onto SO(d) (SVD with the determinant fixed).
//! 3. With the rotations fixed, `min Σ τ_ij ‖t_j − t_i − R_i t̃_ij‖²` is a weighted graph
//!    Laplacian system in the translations.
//!
//! Both systems are solved with the sparse Cholesky of [`super::sparse`].

use super::PoseGraphError;
use super::graph::{EdgeKind, PoseGraph};
use super::sparse::{BlockPattern, SparseCholesky};
use super::variable::{PoseVariable, project_to_so2, project_to_so3};
use flowloop_geometry::{Mat3, Vec3};
use std::collections::VecDeque;

/// How to initialise a graph before optimising it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum InitMethod {
    /// Chordal relaxation (SE(2)/SE(3)).
    #[default]
    Chordal,
    /// Compose measurements along a spanning tree that follows odometry edges first.
    Odometry,
    /// Outlier-robust convex relaxation solved with clarabel
    /// ([`super::robust_convex_initialization`]).
    RobustConvex,
    /// Keep the current estimates (e.g. the g2o vertices, or a warm start).
    Keep,
}

/// Applies `method` to the graph's estimates.
///
/// # Errors
/// As [`chordal_initialization`] / [`odometry_initialization`].
pub fn initialize<V: PoseVariable<D>, const D: usize>(
    graph: &mut PoseGraph<V, D>,
    method: InitMethod,
) -> Result<(), PoseGraphError> {
    match method {
        InitMethod::Chordal => chordal_initialization(graph),
        InitMethod::Odometry => odometry_initialization(graph),
        InitMethod::RobustConvex => super::convex::robust_convex_initialization(graph).map(|_| ()),
        InitMethod::Keep => graph.check_connected(),
    }
}

/// Nodes held during initialisation: the effective fixed nodes, or node 0 if only priors anchor
/// the graph.
fn anchors<V: PoseVariable<D>, const D: usize>(graph: &PoseGraph<V, D>) -> Vec<bool> {
    let mut a = graph.effective_fixed();
    if !a.iter().any(|&b| b) && !a.is_empty() {
        a[0] = true;
    }
    a
}

/// Chordal initialisation (see the module docs). Anchors keep their current estimate.
///
/// # Errors
/// [`PoseGraphError::Disconnected`]; [`PoseGraphError::Unsupported`] for Sim(3);
/// [`PoseGraphError::Singular`] if a system is not positive definite.
pub fn chordal_initialization<V: PoseVariable<D>, const D: usize>(
    graph: &mut PoseGraph<V, D>,
) -> Result<(), PoseGraphError> {
    graph.check_connected()?;
    if V::from_rotation_translation(&Mat3::identity(), &Vec3::zeros()).is_none()
        || V::isotropic_weights(&nalgebra::SMatrix::<f64, D, D>::identity()).is_none()
    {
        return Err(PoseGraphError::Unsupported(format!(
            "chordal initialisation is defined for SE(2) and SE(3), not {}",
            V::NAME
        )));
    }
    let d = V::ROT_DIM;
    let n = graph.num_nodes();
    let anchored = anchors(graph);
    let mut var = vec![None; n];
    let mut nv = 0;
    for (i, &a) in anchored.iter().enumerate() {
        if !a {
            var[i] = Some(nv);
            nv += 1;
        }
    }
    let mut weights = Vec::with_capacity(graph.num_edges());
    for e in graph.edges() {
        let w = V::isotropic_weights(&e.information).ok_or_else(|| {
            PoseGraphError::Singular(format!(
                "edge {} -> {}: singular information block",
                e.from, e.to
            ))
        })?;
        weights.push(w);
    }
    let rot = |p: &V| p.rotation3();
    let pairs: Vec<(usize, usize)> = graph
        .edge_indices()
        .iter()
        .filter_map(|&(i, j)| Some((var[i]?, var[j]?)))
        .collect();

    // 1. Relaxed rotations.
    let mut rotations: Vec<Mat3> = graph.poses().iter().map(rot).collect();
    if nv > 0 {
        let p = BlockPattern::new(nv, d, pairs.iter().copied());
        let mut vals = vec![0.0; p.nnz()];
        let mut rhs = vec![0.0; nv * d * d]; // column k of the RHS at rhs[k*nv*d ..]
        let nd = nv * d;
        for (e, (&(i, j), &(kappa, _))) in graph
            .edges()
            .iter()
            .zip(graph.edge_indices().iter().zip(&weights))
        {
            let rz = e.measurement.rotation3();
            match (var[i], var[j]) {
                (Some(a), Some(b)) => {
                    p.add_diag(&mut vals, a, |r, c| if r == c { kappa } else { 0.0 });
                    p.add_diag(&mut vals, b, |r, c| if r == c { kappa } else { 0.0 });
                    if let Some(s) = p.slot(a, b) {
                        if b > a {
                            // Block (row j, col i) = −κ R̃ᵀ.
                            p.add_offdiag(&mut vals, s, |r, c| -kappa * rz[(c, r)]);
                        } else {
                            // Block (row i, col j) = −κ R̃.
                            p.add_offdiag(&mut vals, s, |r, c| -kappa * rz[(r, c)]);
                        }
                    }
                }
                (None, Some(b)) => {
                    p.add_diag(&mut vals, b, |r, c| if r == c { kappa } else { 0.0 });
                    let yi = rotations[i].transpose();
                    let m = rz.transpose() * yi;
                    for k in 0..d {
                        for r in 0..d {
                            rhs[k * nd + b * d + r] += kappa * m[(r, k)];
                        }
                    }
                }
                (Some(a), None) => {
                    p.add_diag(&mut vals, a, |r, c| if r == c { kappa } else { 0.0 });
                    let yj = rotations[j].transpose();
                    let m = rz * yj;
                    for k in 0..d {
                        for r in 0..d {
                            rhs[k * nd + a * d + r] += kappa * m[(r, k)];
                        }
                    }
                }
                (None, None) => {}
            }
        }
        let mut chol = SparseCholesky::new(&p).map_err(PoseGraphError::Singular)?;
        chol.factorize(&p, &vals).map_err(|_| {
            PoseGraphError::Singular("chordal rotation system is not positive definite".into())
        })?;
        for k in 0..d {
            chol.solve_in_place(&mut rhs[k * nd..(k + 1) * nd]);
        }
        for (node, v) in var.iter().enumerate() {
            if let Some(a) = *v {
                let mut y = Mat3::zeros();
                for k in 0..d {
                    for r in 0..d {
                        y[(r, k)] = rhs[k * nd + a * d + r];
                    }
                }
                let m = y.transpose();
                rotations[node] = if d == 2 {
                    project_to_so2(&m)
                } else {
                    project_to_so3(&m)
                };
            }
        }
    }

    // 2. Translations with the rotations fixed.
    let mut translations: Vec<Vec3> = graph.poses().iter().map(|p| p.translation3()).collect();
    if nv > 0 {
        let p = BlockPattern::new(nv, 1, pairs.iter().copied());
        let mut vals = vec![0.0; p.nnz()];
        let mut rhs = vec![0.0; nv * d];
        for (e, (&(i, j), &(_, tau))) in graph
            .edges()
            .iter()
            .zip(graph.edge_indices().iter().zip(&weights))
        {
            let c = rotations[i] * e.measurement.translation3();
            match (var[i], var[j]) {
                (Some(a), Some(b)) => {
                    p.add_diag(&mut vals, a, |_, _| tau);
                    p.add_diag(&mut vals, b, |_, _| tau);
                    if let Some(s) = p.slot(a, b) {
                        p.add_offdiag(&mut vals, s, |_, _| -tau);
                    }
                    for k in 0..d {
                        rhs[k * nv + b] += tau * c[k];
                        rhs[k * nv + a] -= tau * c[k];
                    }
                }
                (None, Some(b)) => {
                    p.add_diag(&mut vals, b, |_, _| tau);
                    for k in 0..d {
                        rhs[k * nv + b] += tau * (c[k] + translations[i][k]);
                    }
                }
                (Some(a), None) => {
                    p.add_diag(&mut vals, a, |_, _| tau);
                    for k in 0..d {
                        rhs[k * nv + a] += tau * (translations[j][k] - c[k]);
                    }
                }
                (None, None) => {}
            }
        }
        let mut chol = SparseCholesky::new(&p).map_err(PoseGraphError::Singular)?;
        chol.factorize(&p, &vals).map_err(|_| {
            PoseGraphError::Singular("chordal translation system is not positive definite".into())
        })?;
        for k in 0..d {
            chol.solve_in_place(&mut rhs[k * nv..(k + 1) * nv]);
        }
        for (node, v) in var.iter().enumerate() {
            if let Some(a) = *v {
                for k in 0..d {
                    translations[node][k] = rhs[k * nv + a];
                }
            }
        }
    }
    let anchored_flags = anchored;
    for (node, pose) in graph.poses_mut().iter_mut().enumerate() {
        if anchored_flags[node] {
            continue;
        }
        if let Some(p) = V::from_rotation_translation(&rotations[node], &translations[node]) {
            *pose = p;
        }
    }
    Ok(())
}

/// Odometry initialisation: breadth-first from the anchors along odometry edges, then along any
/// edge for what is left, composing `x_j = x_i · z` (or `x_i = x_j · z⁻¹`).
///
/// # Errors
/// [`PoseGraphError::Disconnected`].
pub fn odometry_initialization<V: PoseVariable<D>, const D: usize>(
    graph: &mut PoseGraph<V, D>,
) -> Result<(), PoseGraphError> {
    graph.check_connected()?;
    let n = graph.num_nodes();
    let anchored = anchors(graph);
    let mut adj_odo: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n];
    let mut adj_all: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n];
    for (k, (e, &(i, j))) in graph.edges().iter().zip(graph.edge_indices()).enumerate() {
        if e.kind == EdgeKind::Odometry {
            adj_odo[i].push((k, j));
            adj_odo[j].push((k, i));
        }
        adj_all[i].push((k, j));
        adj_all[j].push((k, i));
    }
    let mut visited = anchored.clone();
    let mut poses = graph.poses().to_vec();
    let edges = graph.edges();
    let idx = graph.edge_indices();
    for adj in [&adj_odo, &adj_all] {
        let mut queue: VecDeque<usize> = (0..n).filter(|&i| visited[i]).collect();
        while let Some(u) = queue.pop_front() {
            for &(k, v) in &adj[u] {
                if visited[v] {
                    continue;
                }
                let (i, _) = idx[k];
                let z = edges[k].measurement;
                poses[v] = if i == u {
                    poses[u].compose(&z)
                } else {
                    poses[u].compose(&z.inverse())
                };
                visited[v] = true;
                queue.push_back(v);
            }
        }
    }
    graph.poses_mut().copy_from_slice(&poses);
    Ok(())
}
