//! Outlier-robust convex initialisation with clarabel (second-order cone programs).
//!
//! The chordal initialisation ([`super::chordal_initialization`]) is a least-squares problem, so a
//! few wrong loop closures drag the whole estimate. Replacing the squared norm of each loop
//! residual by the norm itself keeps the problem convex — a second-order cone program with a
//! certified global optimum, independent of any initial guess — while an outlier's pull no
//! longer grows with its residual (the group-lasso / least-unsquared-deviations effect):
//!
//! 1. rotations, relaxed as in the chordal method:
//!    `min Σ_odometry κ‖Y_j − R̃ᵀY_i‖²_F + Σ_loops √κ ‖Y_j − R̃ᵀY_i‖_F` over `Y_i = R_iᵀ ∈ ℝ^{d×d}`,
//!    then each `Y_iᵀ` projected onto SO(d);
//! 2. translations with those rotations:
//!    `min Σ_odometry τ‖t_j − t_i − R_i t̃‖² + Σ_loops √τ ‖t_j − t_i − R_i t̃‖`.
//!
//! Odometry edges stay quadratic (they are trusted); each loop residual `r_e` becomes an epigraph
//! variable `u_e ≥ ‖r_e‖` (a second-order cone). Clarabel's interior-point method solves each
//! program to its default 1e-8 gap, so the result is the global optimum of the relaxation, which
//! then seeds graduated non-convexity. Why not an SDP certificate with clarabel here: its PSD
//! cone needs the `sdp` feature (BLAS/LAPACK), which this crate does not enable.

use super::PoseGraphError;
use super::graph::{EdgeKind, PoseGraph};
use super::variable::{PoseVariable, project_to_so2, project_to_so3};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use flowloop_geometry::{Mat3, Vec3};

/// One affine row `Σ coef·x[idx] + constant`.
struct Row {
    terms: Vec<(usize, f64)>,
    constant: f64,
}

/// A residual block, squared (`weight·‖r‖²`) or robust (`weight·‖r‖`).
struct Term {
    rows: Vec<Row>,
    weight: f64,
    robust: bool,
}

/// Statistics of one convex solve.
#[derive(Clone, Debug)]
pub struct ConvexSolveInfo {
    /// Interior-point iterations.
    pub iterations: u32,
    /// Optimal objective value.
    pub objective: f64,
    /// Clarabel's solve time in seconds.
    pub seconds: f64,
    /// Clarabel's status, as text.
    pub status: String,
}

/// What [`robust_convex_initialization`] did.
#[derive(Clone, Debug)]
pub struct RobustInitReport {
    /// The rotation program.
    pub rotations: ConvexSolveInfo,
    /// The translation program.
    pub translations: ConvexSolveInfo,
}

fn solve_terms(
    nbase: usize,
    terms: &[Term],
) -> Result<(Vec<f64>, ConvexSolveInfo), PoseGraphError> {
    let nrob = terms.iter().filter(|t| t.robust).count();
    let n = nbase + nrob;
    let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
    let mut q = vec![0.0; n];
    let (mut ai, mut aj, mut av) = (Vec::new(), Vec::new(), Vec::new());
    let mut b = Vec::new();
    let mut cones = Vec::new();
    let mut u = nbase;
    for t in terms {
        if t.robust {
            let r0 = b.len();
            ai.push(r0);
            aj.push(u);
            av.push(-1.0);
            b.push(0.0);
            q[u] += t.weight;
            for (k, row) in t.rows.iter().enumerate() {
                for &(c, v) in &row.terms {
                    ai.push(r0 + 1 + k);
                    aj.push(c);
                    av.push(-v);
                }
                b.push(row.constant);
            }
            cones.push(SupportedConeT::SecondOrderConeT(1 + t.rows.len()));
            u += 1;
        } else {
            for row in &t.rows {
                for &(c1, v1) in &row.terms {
                    q[c1] += 2.0 * t.weight * row.constant * v1;
                    for &(c2, v2) in &row.terms {
                        if c1 <= c2 {
                            pi.push(c1);
                            pj.push(c2);
                            pv.push(2.0 * t.weight * v1 * v2);
                        }
                    }
                }
            }
        }
    }
    // Pairs (c1, c2) with c1 < c2 were pushed once per ordered pair with c1 <= c2, i.e. once for
    // each unordered pair: the upper triangle of 2w·CᵀC exactly.
    let p = CscMatrix::new_from_triplets(n, n, pi, pj, pv);
    let m = b.len();
    let a = CscMatrix::new_from_triplets(m, n, ai, aj, av);
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .build()
        .map_err(|e| PoseGraphError::Convex(format!("settings: {e:?}")))?;
    let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings)
        .map_err(|e| PoseGraphError::Convex(format!("setup: {e:?}")))?;
    solver.solve();
    let sol = &solver.solution;
    let info = ConvexSolveInfo {
        iterations: sol.iterations,
        objective: sol.obj_val,
        seconds: sol.solve_time,
        status: format!("{:?}", sol.status),
    };
    match sol.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => Ok((sol.x[..nbase].to_vec(), info)),
        s => Err(PoseGraphError::Convex(format!(
            "clarabel ended with status {s:?}"
        ))),
    }
}

/// Outlier-robust convex initialisation (see the module docs): odometry edges quadratic, loop
/// edges as unsquared norms, solved as two SOCPs with clarabel. Anchors keep their estimate.
///
/// # Errors
/// [`PoseGraphError::Disconnected`], [`PoseGraphError::Unsupported`] (Sim(3)),
/// [`PoseGraphError::Convex`] if clarabel fails.
pub fn robust_convex_initialization<V: PoseVariable<D>, const D: usize>(
    graph: &mut PoseGraph<V, D>,
) -> Result<RobustInitReport, PoseGraphError> {
    graph.check_connected()?;
    if V::from_rotation_translation(&Mat3::identity(), &Vec3::zeros()).is_none() {
        return Err(PoseGraphError::Unsupported(format!(
            "convex initialisation is defined for SE(2) and SE(3), not {}",
            V::NAME
        )));
    }
    let d = V::ROT_DIM;
    let n = graph.num_nodes();
    let mut anchored = graph.effective_fixed();
    if !anchored.iter().any(|&b| b) {
        anchored[0] = true;
    }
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
        weights.push(V::isotropic_weights(&e.information).ok_or_else(|| {
            PoseGraphError::Singular(format!(
                "edge {} -> {}: singular information block",
                e.from, e.to
            ))
        })?);
    }
    let rot0: Vec<Mat3> = graph.poses().iter().map(|p| p.rotation3()).collect();

    // 1. Rotations: unknown Y_i column k entry r at var·d² + k·d + r.
    let mut terms = Vec::with_capacity(graph.num_edges());
    for (e, (&(i, j), &(kappa, _))) in graph
        .edges()
        .iter()
        .zip(graph.edge_indices().iter().zip(&weights))
    {
        let rzt = e.measurement.rotation3().transpose();
        let mut rows = Vec::with_capacity(d * d);
        for k in 0..d {
            for r in 0..d {
                let mut row = Row {
                    terms: Vec::with_capacity(1 + d),
                    constant: 0.0,
                };
                // (Y_j)_{r,k}
                match var[j] {
                    Some(b) => row.terms.push((b * d * d + k * d + r, 1.0)),
                    None => row.constant += rot0[j][(k, r)],
                }
                // −Σ_c R̃ᵀ[r, c] (Y_i)_{c,k}
                for c in 0..d {
                    let coef = -rzt[(r, c)];
                    match var[i] {
                        Some(a) => row.terms.push((a * d * d + k * d + c, coef)),
                        None => row.constant += coef * rot0[i][(k, c)],
                    }
                }
                rows.push(row);
            }
        }
        let robust = e.kind == EdgeKind::Loop;
        terms.push(Term {
            rows,
            weight: if robust { kappa.sqrt() } else { kappa },
            robust,
        });
    }
    let (y, rot_info) = solve_terms(nv * d * d, &terms)?;
    let mut rotations = rot0.clone();
    for (node, v) in var.iter().enumerate() {
        if let Some(a) = *v {
            let mut m = Mat3::zeros();
            for k in 0..d {
                for r in 0..d {
                    // Y = Rᵀ, so R[k, r] = Y[r, k].
                    m[(k, r)] = y[a * d * d + k * d + r];
                }
            }
            rotations[node] = if d == 2 {
                project_to_so2(&m)
            } else {
                project_to_so3(&m)
            };
        }
    }

    // 2. Translations: unknown t_i entry r at var·d + r.
    let t0: Vec<Vec3> = graph.poses().iter().map(|p| p.translation3()).collect();
    let mut terms = Vec::with_capacity(graph.num_edges());
    for (e, (&(i, j), &(_, tau))) in graph
        .edges()
        .iter()
        .zip(graph.edge_indices().iter().zip(&weights))
    {
        let c = rotations[i] * e.measurement.translation3();
        let mut rows = Vec::with_capacity(d);
        for r in 0..d {
            let mut row = Row {
                terms: Vec::with_capacity(2),
                constant: -c[r],
            };
            match var[j] {
                Some(b) => row.terms.push((b * d + r, 1.0)),
                None => row.constant += t0[j][r],
            }
            match var[i] {
                Some(a) => row.terms.push((a * d + r, -1.0)),
                None => row.constant -= t0[i][r],
            }
            rows.push(row);
        }
        let robust = e.kind == EdgeKind::Loop;
        terms.push(Term {
            rows,
            weight: if robust { tau.sqrt() } else { tau },
            robust,
        });
    }
    let (t, trans_info) = solve_terms(nv * d, &terms)?;
    for (node, pose) in graph.poses_mut().iter_mut().enumerate() {
        if let Some(a) = var[node] {
            let mut tr = Vec3::zeros();
            for r in 0..d {
                tr[r] = t[a * d + r];
            }
            if let Some(p) = V::from_rotation_translation(&rotations[node], &tr) {
                *pose = p;
            }
        }
    }
    Ok(RobustInitReport {
        rotations: rot_info,
        translations: trans_info,
    })
}
