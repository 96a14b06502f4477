//! Pose-graph optimisation: SE(2), SE(3) and Sim(3) graphs, g2o files, chordal initialisation,
//! Levenberg-Marquardt with sparse Cholesky, robust loop closures and the SE-Sync objective.
//!
//! # Model
//!
//! Nodes `x_i` are poses `world_from_node` ([`Se2`], [`flowloop_geometry::Se3`],
//! [`flowloop_geometry::Sim3`]); an edge `(i, j)` measures `z = x_i⁻¹ x_j` with an information
//! matrix `Λ` on the tangent error `e = [t(E); log R(E) (; ln s(E))]`, `E = z⁻¹ x_i⁻¹ x_j`
//! (translation first, as everywhere in [`flowloop_geometry`]). Perturbations are on the right,
//! `x ⊕ δ = x · exp(δ)`; every Jacobian is analytic and checked against finite differences in
//! `tests/pose_graph.rs`. Gauge freedom is removed by fixed nodes or priors; by default the
//! first node is held.
//!
//! # Objectives
//!
//! - **χ²** (g2o): `Σ eᵀ Λ e`.
//! - **SE-Sync** (Rosen et al., IJRR 2019):
//!   `F = Σ κ‖R_j − R_i R̃‖²_F + τ‖t_j − t_i − R_i t̃‖²`, no ½, with
//!   `τ = 3 / tr(Λ_tt⁻¹)`, `κ = 3 / (2 tr(Λ_rr⁻¹))` in 3-D and `τ = 2 / tr(Λ_tt⁻¹)`, `κ = Λ_θθ` in
//!   2-D ([`sesync_objective`]).
//!
//! [`Weighting::Isotropic`] weights the tangent error with SE-Sync's `κ`, `τ` (precision `τ` on
//! translation, `2κ` on the rotation vector, as GTSAM did in the SE-Sync paper); it reaches the
//! published optima and converges quadratically. [`Weighting::Chordal`] minimises `F` itself.
//! [`Weighting::FullInformation`] minimises χ², whose minimiser is a different point (on
//! sphere2500 its `F` is 1729.98, not 1687.0).
//!
//! # Robustness and convexity
//!
//! Loop edges ([`EdgeKind::Loop`]) can take a robust kernel or graduated non-convexity
//! ([`Robust`]); odometry edges are trusted. [`robust_convex_initialization`] solves an
//! outlier-robust relaxation of the chordal initialisation as two second-order cone programs with
//! clarabel: convex, so its global optimum does not depend on a starting point (see [`robust_convex_initialization`]).

mod convex;
mod g2o;
mod graph;
mod init;
mod objective;
mod robust;
mod solver;
mod sparse;
mod summary;
mod variable;

pub use convex::{ConvexSolveInfo, RobustInitReport, robust_convex_initialization};
pub use g2o::{G2oGraph, G2oReadReport, format_g2o, read_g2o, read_g2o_with_report, write_g2o};
pub use graph::{Edge, EdgeId, EdgeKind, NodeId, PoseGraph, Prior};
pub use init::{InitMethod, chordal_initialization, initialize, odometry_initialization};
pub use objective::{chi2, sesync_objective};
pub use robust::{GncParams, Robust, RobustKernel, chi2_99};
pub use solver::{
    IterationEvent, Method, NoObserver, Observer, SolveReport, Solver, SolverParams, Weighting,
    optimize, solve_incrementally,
};
pub use summary::{PgoSummary, optimize_g2o};
pub use variable::{
    MAX_ROWS, PoseVariable, ResidualJacobians, Se2, project_to_so2, project_to_so3, wrap_angle,
};

use flowloop_io::formats::FormatError;

/// A 2-D pose graph.
pub type PoseGraph2 = PoseGraph<Se2, 3>;
/// A 3-D pose graph.
pub type PoseGraph3 = PoseGraph<flowloop_geometry::Se3, 6>;
/// A Sim(3) pose graph (monocular: scale drifts).
pub type PoseGraphSim3 = PoseGraph<flowloop_geometry::Sim3, 7>;

/// Errors of the pose-graph module.
#[derive(Debug, thiserror::Error)]
pub enum PoseGraphError {
    /// A g2o file is unreadable or malformed (file and line in the message).
    #[error(transparent)]
    Format(#[from] FormatError),
    /// An edge, prior or query names a node that is not in the graph.
    #[error("unknown node {0}")]
    UnknownNode(NodeId),
    /// A node id was added twice.
    #[error("node {0} already exists")]
    DuplicateNode(NodeId),
    /// An edge connects a node to itself.
    #[error("edge from node {0} to itself")]
    SelfLoop(NodeId),
    /// An information matrix is not symmetric positive definite.
    #[error(
        "{what}: information matrix is not symmetric positive definite (smallest eigenvalue {min_eigenvalue:.3e})"
    )]
    NotPositiveDefinite {
        /// Which edge or prior.
        what: String,
        /// Its smallest eigenvalue (NaN if not symmetric or not finite).
        min_eigenvalue: f64,
    },
    /// Some part of the graph is connected to no fixed node or prior.
    #[error(
        "the graph has {components} connected components and node {node} is in one that no fixed node or prior anchors"
    )]
    Disconnected {
        /// Number of connected components.
        components: usize,
        /// A node of an unanchored component.
        node: NodeId,
    },
    /// The graph has no nodes.
    #[error("the graph is empty")]
    Empty,
    /// A value is NaN or infinite.
    #[error("non-finite value: {0}")]
    NonFinite(String),
    /// The operation is not defined for this group or setting.
    #[error("unsupported: {0}")]
    Unsupported(String),
    /// A linear system could not be solved.
    #[error("linear solve failed: {0}")]
    Singular(String),
    /// The convex solver failed.
    #[error("convex solver: {0}")]
    Convex(String),
}
