//! g2o text files: `VERTEX_SE3:QUAT`, `EDGE_SE3:QUAT`, `VERTEX_SE2`, `EDGE_SE2` and `FIX`.
//!
//! - `VERTEX_SE3:QUAT id x y z qx qy qz qw`, `EDGE_SE3:QUAT i j x y z qx qy qz qw` + the 21
//!   upper-triangular entries (row-major) of the 6x6 information in `[x y z rx ry rz]` order.
//! - `VERTEX_SE2 id x y θ`, `EDGE_SE2 i j x y θ` + 6 upper-triangular entries of the 3x3
//!   information in `[x y θ]` order.
//! - `FIX id` holds a vertex.
//!
//! The information block of the rotation is used as the information of the rotation-vector
//! error (as GTSAM's `readG2o` does). Files without vertices (SE-Sync's `manhattan`, `CSAIL`)
//! get one node per id seen in the edges, at the identity, to be initialised. Edges `(i, i+1)`
//! are odometry; every other edge is a loop closure.

use super::PoseGraphError;
use super::graph::{Edge, EdgeKind, NodeId, PoseGraph, check_information};
use super::variable::{PoseVariable, Se2};
use flowloop_geometry::{Quat, Se3, Vec3, na};
use flowloop_io::formats::{FormatError, QUATERNION_TOLERANCE, data_lines, parse_floats};
use std::collections::HashSet;
use std::fmt::Write as _;
use std::path::Path;

/// A graph read from a g2o file.
#[derive(Clone, Debug)]
pub enum G2oGraph {
    /// A 2-D graph (`VERTEX_SE2` / `EDGE_SE2`).
    Se2(PoseGraph<Se2, 3>),
    /// A 3-D graph (`VERTEX_SE3:QUAT` / `EDGE_SE3:QUAT`).
    Se3(PoseGraph<Se3, 6>),
}

impl G2oGraph {
    /// Number of nodes.
    pub fn num_nodes(&self) -> usize {
        match self {
            Self::Se2(g) => g.num_nodes(),
            Self::Se3(g) => g.num_nodes(),
        }
    }
    /// Number of edges.
    pub fn num_edges(&self) -> usize {
        match self {
            Self::Se2(g) => g.num_edges(),
            Self::Se3(g) => g.num_edges(),
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Dim {
    Two,
    Three,
}

/// A pose type with a g2o representation.
trait G2oPose<const D: usize>: PoseVariable<D> {
    const VERTEX: &'static str;
    const EDGE: &'static str;
    const VERTEX_VALUES: usize;
    /// Leading entries of the tangent that are translation (the rest is rotation).
    const TRANSLATION_DIM: usize;
    fn parse_pose(v: &[f64]) -> Result<Self, String>;
    fn format_pose(&self, out: &mut String);
}

impl G2oPose<3> for Se2 {
    const VERTEX: &'static str = "VERTEX_SE2";
    const EDGE: &'static str = "EDGE_SE2";
    const VERTEX_VALUES: usize = 3;
    const TRANSLATION_DIM: usize = 2;
    fn parse_pose(v: &[f64]) -> Result<Self, String> {
        Ok(Se2::new(v[2], v[0], v[1]))
    }
    fn format_pose(&self, out: &mut String) {
        let _ = write!(
            out,
            "{} {} {}",
            self.translation.x, self.translation.y, self.angle
        );
    }
}

impl G2oPose<6> for Se3 {
    const VERTEX: &'static str = "VERTEX_SE3:QUAT";
    const EDGE: &'static str = "EDGE_SE3:QUAT";
    const VERTEX_VALUES: usize = 7;
    const TRANSLATION_DIM: usize = 3;
    fn parse_pose(v: &[f64]) -> Result<Self, String> {
        let q = na::Quaternion::new(v[6], v[3], v[4], v[5]);
        let norm = q.norm();
        if (norm - 1.0).abs() > QUATERNION_TOLERANCE {
            return Err(format!("quaternion norm {norm} is not 1"));
        }
        Ok(Se3::new(
            Quat::from_quaternion(q),
            Vec3::new(v[0], v[1], v[2]),
        ))
    }
    fn format_pose(&self, out: &mut String) {
        let t = self.translation;
        let q = self.rotation.quaternion();
        let _ = write!(
            out,
            "{} {} {} {} {} {} {}",
            t.x, t.y, t.z, q.i, q.j, q.k, q.w
        );
    }
}

struct RawEdge<V, const D: usize> {
    line: usize,
    from: u64,
    to: u64,
    z: V,
    info: na::SMatrix<f64, D, D>,
}

fn parse_id(path: &Path, line: usize, tok: Option<&str>, what: &str) -> Result<u64, FormatError> {
    let tok = tok.ok_or_else(|| FormatError::line(path, line, format!("missing {what}")))?;
    tok.parse::<u64>().map_err(|_| {
        FormatError::line(
            path,
            line,
            format!("{what} '{tok}' is not a non-negative integer"),
        )
    })
}

/// The block-diagonal part of an information matrix: the translation block (the first `t`
/// rows and columns) and the rotation block, with the coupling between them set to zero.
fn without_coupling<const D: usize>(
    info: &na::SMatrix<f64, D, D>,
    t: usize,
) -> na::SMatrix<f64, D, D> {
    let mut b = *info;
    for r in 0..D {
        for c in 0..D {
            if (r < t) != (c < t) {
                b[(r, c)] = 0.0;
            }
        }
    }
    b
}

/// What [`read_g2o_with_report`] accepted with a change.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct G2oReadReport {
    /// The file.
    pub path: std::path::PathBuf,
    /// 1-based lines of edges whose full information matrix is indefinite while its translation
    /// and rotation blocks are each positive definite: the coupling between the blocks was
    /// dropped (the blocks, and so the SE-Sync isotropic weights, are kept exactly).
    pub coupling_dropped: Vec<usize>,
}

impl G2oReadReport {
    /// One warning line summarising the changes (file, first line, count), or `None`.
    pub fn warning(&self) -> Option<String> {
        let first = self.coupling_dropped.first()?;
        Some(format!(
            "{}:{first}: {} edge information matrices are indefinite with positive-definite \
             translation and rotation blocks (first at this line); their translation-rotation \
             coupling was dropped",
            self.path.display(),
            self.coupling_dropped.len()
        ))
    }
}

fn read_typed<V: G2oPose<D>, const D: usize>(
    path: &Path,
    lines: &[(usize, String)],
    report: &mut G2oReadReport,
) -> Result<PoseGraph<V, D>, PoseGraphError> {
    let mut vertices: Vec<(usize, u64, V)> = Vec::new();
    let mut edges: Vec<RawEdge<V, D>> = Vec::new();
    let mut fixes: Vec<(usize, u64)> = Vec::new();
    let n_info = D * (D + 1) / 2;
    for (ln, text) in lines {
        let ln = *ln;
        let mut toks = text.split_whitespace();
        let tag = toks.next().unwrap_or("");
        if tag == V::VERTEX {
            let id = parse_id(path, ln, toks.next(), "vertex id")?;
            let rest: Vec<&str> = toks.collect();
            let v = parse_floats(path, ln, &rest.join(" "), Some(V::VERTEX_VALUES))?;
            let pose = V::parse_pose(&v).map_err(|m| FormatError::line(path, ln, m))?;
            vertices.push((ln, id, pose));
        } else if tag == V::EDGE {
            let from = parse_id(path, ln, toks.next(), "first vertex id")?;
            let to = parse_id(path, ln, toks.next(), "second vertex id")?;
            let rest: Vec<&str> = toks.collect();
            let v = parse_floats(path, ln, &rest.join(" "), Some(V::VERTEX_VALUES + n_info))?;
            let z = V::parse_pose(&v[..V::VERTEX_VALUES])
                .map_err(|m| FormatError::line(path, ln, m))?;
            let mut info = na::SMatrix::<f64, D, D>::zeros();
            let mut k = V::VERTEX_VALUES;
            for r in 0..D {
                for c in r..D {
                    info[(r, c)] = v[k];
                    info[(c, r)] = v[k];
                    k += 1;
                }
            }
            if let Err(min) = check_information(&info) {
                // SE-Sync and GTSAM read files (SE-Sync's `cubicle`) whose full information is
                // indefinite only through the translation-rotation coupling: the isotropic
                // weights need the diagonal blocks alone, so when both are positive definite
                // the coupling is dropped (which keeps those blocks, and with them the SE-Sync
                // objective, exactly) and the edge is reported. Anything else stays an error.
                let dropped = min
                    .is_finite()
                    .then(|| without_coupling(&info, V::TRANSLATION_DIM))
                    .filter(|b| check_information(b).is_ok());
                match dropped {
                    Some(b) => {
                        info = b;
                        report.coupling_dropped.push(ln);
                    }
                    None => {
                        return Err(FormatError::line(
                            path,
                            ln,
                            format!(
                                "information matrix is not positive definite (smallest eigenvalue \
                                 {min:.3e}); its translation or rotation block is not positive definite either"
                            ),
                        )
                        .into());
                    }
                }
            }
            if from == to {
                return Err(FormatError::line(
                    path,
                    ln,
                    format!("edge from vertex {from} to itself"),
                )
                .into());
            }
            edges.push(RawEdge {
                line: ln,
                from,
                to,
                z,
                info,
            });
        } else if tag == "FIX" {
            let id = parse_id(path, ln, toks.next(), "vertex id")?;
            fixes.push((ln, id));
        } else if tag.starts_with("VERTEX_") || tag.starts_with("EDGE_") {
            return Err(FormatError::line(
                path,
                ln,
                format!("'{tag}' in a file of {} / {} elements", V::VERTEX, V::EDGE),
            )
            .into());
        } else {
            return Err(
                FormatError::line(path, ln, format!("unsupported g2o element '{tag}'")).into(),
            );
        }
    }
    let mut graph = PoseGraph::new();
    if vertices.is_empty() {
        let mut ids: Vec<u64> = edges.iter().flat_map(|e| [e.from, e.to]).collect();
        ids.sort_unstable();
        ids.dedup();
        for id in ids {
            graph.add_node(NodeId(id), V::identity())?;
        }
    } else {
        let mut seen = HashSet::new();
        for (ln, id, pose) in vertices {
            if !seen.insert(id) {
                return Err(
                    FormatError::line(path, ln, format!("vertex {id} defined twice")).into(),
                );
            }
            graph.add_node(NodeId(id), pose)?;
        }
    }
    for e in edges {
        let kind = if e.to == e.from + 1 || e.from == e.to + 1 {
            EdgeKind::Odometry
        } else {
            EdgeKind::Loop
        };
        graph
            .add_edge(Edge {
                from: NodeId(e.from),
                to: NodeId(e.to),
                measurement: e.z,
                information: e.info,
                kind,
            })
            .map_err(|err| match err {
                PoseGraphError::UnknownNode(id) => PoseGraphError::Format(FormatError::line(
                    path,
                    e.line,
                    format!("edge refers to vertex {id}, which the file does not define"),
                )),
                other => PoseGraphError::Format(FormatError::line(path, e.line, other.to_string())),
            })?;
    }
    for (ln, id) in fixes {
        graph.set_fixed(NodeId(id), true).map_err(|_| {
            PoseGraphError::Format(FormatError::line(
                path,
                ln,
                format!("FIX of unknown vertex {id}"),
            ))
        })?;
    }
    if graph.num_nodes() == 0 {
        return Err(FormatError::file(path, "no vertices or edges").into());
    }
    Ok(graph)
}

/// Reads a g2o file. The first `VERTEX_*`/`EDGE_*` line decides 2-D or 3-D.
///
/// # Errors
/// [`PoseGraphError::Format`] with the file and line of the first problem: unreadable file,
/// unknown or mixed element types, wrong number of values, non-numbers, non-unit quaternions,
/// information matrices that are not symmetric positive definite, edges to undefined vertices,
/// duplicate vertices. An edge whose information is indefinite only through its
/// translation-rotation coupling is accepted with the coupling dropped
/// ([`read_g2o_with_report`] says which).
pub fn read_g2o(path: &Path) -> Result<G2oGraph, PoseGraphError> {
    read_g2o_with_report(path).map(|(g, _)| g)
}

/// [`read_g2o`], also returning what was accepted with a change ([`G2oReadReport`]; print its
/// [`G2oReadReport::warning`]).
///
/// # Errors
/// As [`read_g2o`].
pub fn read_g2o_with_report(path: &Path) -> Result<(G2oGraph, G2oReadReport), PoseGraphError> {
    let mut report = G2oReadReport {
        path: path.to_path_buf(),
        ..G2oReadReport::default()
    };
    let lines = data_lines(path)?;
    let mut dim = None;
    for (ln, text) in &lines {
        let tag = text.split_whitespace().next().unwrap_or("");
        let d = match tag {
            "VERTEX_SE2" | "EDGE_SE2" => Some(Dim::Two),
            "VERTEX_SE3:QUAT" | "EDGE_SE3:QUAT" => Some(Dim::Three),
            "FIX" => None,
            _ => {
                return Err(FormatError::line(
                    path,
                    *ln,
                    format!("unsupported g2o element '{tag}'"),
                )
                .into());
            }
        };
        if d.is_some() {
            dim = d;
            break;
        }
    }
    let graph = match dim {
        Some(Dim::Two) => G2oGraph::Se2(read_typed::<Se2, 3>(path, &lines, &mut report)?),
        Some(Dim::Three) => G2oGraph::Se3(read_typed::<Se3, 6>(path, &lines, &mut report)?),
        None => return Err(FormatError::file(path, "no vertices or edges").into()),
    };
    Ok((graph, report))
}

fn format_typed<V: G2oPose<D>, const D: usize>(graph: &PoseGraph<V, D>) -> String {
    let mut out = String::new();
    for (id, p) in graph.node_ids().iter().zip(graph.poses()) {
        let _ = write!(out, "{} {} ", V::VERTEX, id.0);
        p.format_pose(&mut out);
        out.push('\n');
    }
    for e in graph.edges() {
        let _ = write!(out, "{} {} {} ", V::EDGE, e.from.0, e.to.0);
        e.measurement.format_pose(&mut out);
        for r in 0..D {
            for c in r..D {
                let _ = write!(out, " {}", e.information[(r, c)]);
            }
        }
        out.push('\n');
    }
    for (id, f) in graph.node_ids().iter().zip(graph.fixed()) {
        if *f {
            let _ = writeln!(out, "FIX {}", id.0);
        }
    }
    out
}

/// The g2o text of a graph (vertices at the current estimates, then edges, then `FIX` lines).
pub fn format_g2o(graph: &G2oGraph) -> String {
    match graph {
        G2oGraph::Se2(g) => format_typed(g),
        G2oGraph::Se3(g) => format_typed(g),
    }
}

/// Writes a graph as g2o.
///
/// # Errors
/// [`PoseGraphError::Format`] ([`FormatError::Io`]) if the file cannot be written.
pub fn write_g2o(path: &Path, graph: &G2oGraph) -> Result<(), PoseGraphError> {
    flowloop_io::formats::create_parent_dirs(path)?;
    std::fs::write(path, format_g2o(graph)).map_err(|e| FormatError::io(path, e).into())
}
