//! The pose graph: typed node ids, relative-pose edges with information matrices, priors and
//! fixed nodes (gauge).

use super::PoseGraphError;
use super::variable::PoseVariable;
use flowloop_geometry::na;
use std::collections::HashMap;

/// Identifier of a pose node (the g2o vertex id).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId(pub u64);

impl std::fmt::Display for NodeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// Index of an edge in [`PoseGraph::edges`] (insertion order).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct EdgeId(pub usize);

/// What an edge measures; robust kernels apply to [`EdgeKind::Loop`] edges only.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EdgeKind {
    /// Consecutive poses (odometry), trusted.
    Odometry,
    /// A loop closure (may be wrong).
    Loop,
}

/// A relative-pose measurement `z ≈ x_from⁻¹ · x_to` (`from_from_to`).
#[derive(Clone, Copy, Debug)]
pub struct Edge<V, const D: usize> {
    /// First node.
    pub from: NodeId,
    /// Second node.
    pub to: NodeId,
    /// The measured relative pose `from_from_to`.
    pub measurement: V,
    /// Information matrix of the tangent error (translation, rotation, log-scale order).
    pub information: na::SMatrix<f64, D, D>,
    /// Odometry or loop.
    pub kind: EdgeKind,
}

/// A unary prior `x ≈ measurement` with an information matrix on `log(measurement⁻¹ x)`.
#[derive(Clone, Copy, Debug)]
pub struct Prior<V, const D: usize> {
    /// The node.
    pub node: NodeId,
    /// The prior pose.
    pub measurement: V,
    /// Information matrix.
    pub information: na::SMatrix<f64, D, D>,
}

/// A pose graph over pose type `V` with tangent dimension `D`.
///
/// Nodes keep their current estimate; the solvers update it in place. Gauge freedom is removed
/// by fixed nodes and/or priors; with neither, the solvers hold the first node fixed.
#[derive(Clone, Debug)]
pub struct PoseGraph<V, const D: usize> {
    ids: Vec<NodeId>,
    poses: Vec<V>,
    fixed: Vec<bool>,
    index: HashMap<NodeId, usize>,
    edges: Vec<Edge<V, D>>,
    edge_nodes: Vec<(usize, usize)>,
    priors: Vec<Prior<V, D>>,
}

impl<V: PoseVariable<D>, const D: usize> Default for PoseGraph<V, D> {
    fn default() -> Self {
        Self::new()
    }
}

/// Checks that an information matrix is symmetric positive definite; returns its smallest
/// eigenvalue on failure.
pub(crate) fn check_information<const D: usize>(info: &na::SMatrix<f64, D, D>) -> Result<(), f64> {
    if info.iter().any(|v| !v.is_finite()) {
        return Err(f64::NAN);
    }
    let asym = (info - info.transpose()).abs().max();
    let scale = info.abs().max().max(1e-300);
    if asym > 1e-9 * scale {
        return Err(f64::NAN);
    }
    let eig = min_max_eigen(info);
    let (min, max) = eig;
    if min <= 1e-12 * max.abs().max(1e-300) || min <= 0.0 {
        return Err(min);
    }
    Ok(())
}

/// Smallest and largest eigenvalue of a symmetric matrix.
pub(crate) fn min_max_eigen<const D: usize>(m: &na::SMatrix<f64, D, D>) -> (f64, f64) {
    let e = na::DMatrix::from_column_slice(D, D, m.as_slice()).symmetric_eigenvalues();
    (e.min(), e.max())
}

impl<V: PoseVariable<D>, const D: usize> PoseGraph<V, D> {
    /// An empty graph.
    pub fn new() -> Self {
        Self {
            ids: Vec::new(),
            poses: Vec::new(),
            fixed: Vec::new(),
            index: HashMap::new(),
            edges: Vec::new(),
            edge_nodes: Vec::new(),
            priors: Vec::new(),
        }
    }

    /// Adds a node with an initial estimate.
    ///
    /// # Errors
    /// [`PoseGraphError::DuplicateNode`] if `id` exists, [`PoseGraphError::NonFinite`] if the pose
    /// is not finite.
    pub fn add_node(&mut self, id: NodeId, pose: V) -> Result<(), PoseGraphError> {
        if self.index.contains_key(&id) {
            return Err(PoseGraphError::DuplicateNode(id));
        }
        if !pose.is_finite() {
            return Err(PoseGraphError::NonFinite(format!(
                "initial pose of node {id}"
            )));
        }
        self.index.insert(id, self.ids.len());
        self.ids.push(id);
        self.poses.push(pose);
        self.fixed.push(false);
        Ok(())
    }

    /// Adds an edge between existing nodes and returns its id.
    ///
    /// # Errors
    /// [`PoseGraphError::UnknownNode`], [`PoseGraphError::SelfLoop`],
    /// [`PoseGraphError::NotPositiveDefinite`] (information not symmetric positive definite) or
    /// [`PoseGraphError::NonFinite`].
    pub fn add_edge(&mut self, edge: Edge<V, D>) -> Result<EdgeId, PoseGraphError> {
        let i = self.node_index(edge.from)?;
        let j = self.node_index(edge.to)?;
        if i == j {
            return Err(PoseGraphError::SelfLoop(edge.from));
        }
        if !edge.measurement.is_finite() {
            return Err(PoseGraphError::NonFinite(format!(
                "measurement of edge {} -> {}",
                edge.from, edge.to
            )));
        }
        check_information(&edge.information).map_err(|min_eigenvalue| {
            PoseGraphError::NotPositiveDefinite {
                what: format!("edge {} -> {}", edge.from, edge.to),
                min_eigenvalue,
            }
        })?;
        self.edges.push(edge);
        self.edge_nodes.push((i, j));
        Ok(EdgeId(self.edges.len() - 1))
    }

    /// Adds a unary prior.
    ///
    /// # Errors
    /// As [`Self::add_edge`].
    pub fn add_prior(&mut self, prior: Prior<V, D>) -> Result<(), PoseGraphError> {
        self.node_index(prior.node)?;
        check_information(&prior.information).map_err(|min_eigenvalue| {
            PoseGraphError::NotPositiveDefinite {
                what: format!("prior on node {}", prior.node),
                min_eigenvalue,
            }
        })?;
        self.priors.push(prior);
        Ok(())
    }

    /// Holds a node at its current estimate (or releases it).
    ///
    /// # Errors
    /// [`PoseGraphError::UnknownNode`].
    pub fn set_fixed(&mut self, id: NodeId, fixed: bool) -> Result<(), PoseGraphError> {
        let i = self.node_index(id)?;
        self.fixed[i] = fixed;
        Ok(())
    }

    /// Dense index of a node.
    ///
    /// # Errors
    /// [`PoseGraphError::UnknownNode`].
    pub fn node_index(&self, id: NodeId) -> Result<usize, PoseGraphError> {
        self.index
            .get(&id)
            .copied()
            .ok_or(PoseGraphError::UnknownNode(id))
    }

    /// Number of nodes.
    pub fn num_nodes(&self) -> usize {
        self.ids.len()
    }

    /// Number of edges.
    pub fn num_edges(&self) -> usize {
        self.edges.len()
    }

    /// Node ids in insertion order.
    pub fn node_ids(&self) -> &[NodeId] {
        &self.ids
    }

    /// Current estimates, indexed like [`Self::node_ids`].
    pub fn poses(&self) -> &[V] {
        &self.poses
    }

    /// Mutable current estimates.
    pub fn poses_mut(&mut self) -> &mut [V] {
        &mut self.poses
    }

    /// The estimate of one node.
    ///
    /// # Errors
    /// [`PoseGraphError::UnknownNode`].
    pub fn pose(&self, id: NodeId) -> Result<&V, PoseGraphError> {
        Ok(&self.poses[self.node_index(id)?])
    }

    /// Which nodes are fixed, indexed like [`Self::node_ids`].
    pub fn fixed(&self) -> &[bool] {
        &self.fixed
    }

    /// The edges in insertion order.
    pub fn edges(&self) -> &[Edge<V, D>] {
        &self.edges
    }

    /// `(from, to)` dense node indices of each edge.
    pub fn edge_indices(&self) -> &[(usize, usize)] {
        &self.edge_nodes
    }

    /// The priors.
    pub fn priors(&self) -> &[Prior<V, D>] {
        &self.priors
    }

    /// Nodes whose value is pinned for the solve: the fixed ones, or the first node when there are
    /// neither fixed nodes nor priors.
    pub fn effective_fixed(&self) -> Vec<bool> {
        let mut f = self.fixed.clone();
        if self.priors.is_empty() && !f.iter().any(|&b| b) && !f.is_empty() {
            f[0] = true;
        }
        f
    }

    /// Checks that every connected component is anchored (contains a fixed node or a prior),
    /// which with the default gauge means the graph must be connected.
    ///
    /// # Errors
    /// [`PoseGraphError::Disconnected`] naming a node of an unanchored component.
    pub fn check_connected(&self) -> Result<(), PoseGraphError> {
        let n = self.ids.len();
        if n == 0 {
            return Err(PoseGraphError::Empty);
        }
        let mut uf = UnionFind::new(n);
        for &(i, j) in &self.edge_nodes {
            uf.union(i, j);
        }
        let fixed = self.effective_fixed();
        let mut anchored = vec![false; n];
        for (i, &f) in fixed.iter().enumerate() {
            if f {
                anchored[uf.find(i)] = true;
            }
        }
        for p in &self.priors {
            if let Some(&i) = self.index.get(&p.node) {
                anchored[uf.find(i)] = true;
            }
        }
        let mut roots: Vec<usize> = (0..n).map(|i| uf.find(i)).collect();
        for i in 0..n {
            if !anchored[roots[i]] {
                roots.sort_unstable();
                roots.dedup();
                return Err(PoseGraphError::Disconnected {
                    components: roots.len(),
                    node: self.ids[i],
                });
            }
        }
        Ok(())
    }
}

/// Disjoint sets with path halving.
pub(crate) struct UnionFind {
    parent: Vec<usize>,
}

impl UnionFind {
    pub(crate) fn new(n: usize) -> Self {
        Self {
            parent: (0..n).collect(),
        }
    }
    pub(crate) fn find(&mut self, mut i: usize) -> usize {
        while self.parent[i] != i {
            self.parent[i] = self.parent[self.parent[i]];
            i = self.parent[i];
        }
        i
    }
    pub(crate) fn union(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.parent[ra.max(rb)] = ra.min(rb);
        }
    }
}
