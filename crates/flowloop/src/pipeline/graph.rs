//! The keyframe graph solved with [`crate::pose_graph`]: Sim(3) nodes, odometry edges trusted,
//! loop edges robustified with graduated non-convexity so a wrong loop is rejected rather than
//! bending the map.

use super::{GraphBackend, GraphEdge, GraphError, GraphReport};
use crate::geometry::Sim3;
use crate::pose_graph::{
    Edge, GncParams, NodeId, PoseGraphSim3, Robust, Solver, SolverParams, Weighting, chi2_99,
};

/// Levenberg-Marquardt on the Sim(3) keyframe graph, warm-started from the current poses, with
/// GNC (Geman-McClure) on loop edges at the 99 % χ² threshold of 7 degrees of freedom.
pub struct Sim3GraphBackend {
    solver: Solver,
}

impl Default for Sim3GraphBackend {
    fn default() -> Self {
        let robust = Robust::Gnc(GncParams {
            threshold: chi2_99(7),
            mu_step: 1.4,
            inner_iterations: 10,
        });
        Self {
            solver: Solver::new(SolverParams {
                weighting: Weighting::FullInformation,
                robust,
                max_iterations: 50,
                ..SolverParams::default()
            }),
        }
    }
}

impl GraphBackend for Sim3GraphBackend {
    fn optimize(&mut self, poses: &mut [Sim3], edges: &[GraphEdge]) -> Result<GraphReport, String> {
        self.try_optimize(poses, edges).map_err(|e| e.to_string())
    }

    fn try_optimize(
        &mut self,
        poses: &mut [Sim3],
        edges: &[GraphEdge],
    ) -> Result<GraphReport, GraphError> {
        let mut graph = PoseGraphSim3::new();
        for (i, p) in poses.iter().enumerate() {
            graph.add_node(NodeId(i as u64), *p)?;
        }
        graph.set_fixed(NodeId(0), true)?;
        for e in edges {
            graph.add_edge(Edge {
                from: NodeId(e.from.get() as u64),
                to: NodeId(e.to.get() as u64),
                measurement: e.measurement,
                information: e.information,
                kind: e.kind,
            })?;
        }
        let report = self
            .solver
            .solve(&mut graph, &mut crate::pose_graph::NoObserver)?;
        poses.copy_from_slice(graph.poses());
        Ok(GraphReport {
            rejected_edges: report.rejected_edges.iter().map(|e| e.0).collect(),
            iterations: report.iterations,
            initial_cost: report.initial_cost,
            final_cost: report.final_cost,
        })
    }
}
