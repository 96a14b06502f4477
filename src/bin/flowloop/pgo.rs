//! `flowloop pgo`: optimise a g2o pose graph and print the SE-Sync objective and χ².

use anyhow::{Context, Result};
use clap::ValueEnum;
use flowloop::pose_graph::{
    G2oGraph, GncParams, InitMethod, Robust, RobustKernel, SolverParams, Weighting, chi2_99,
    optimize_g2o, read_g2o_with_report, write_g2o,
};
use std::path::PathBuf;

/// Initialisation choices.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Init {
    /// Chordal relaxation.
    Chordal,
    /// Odometry chaining.
    Odometry,
    /// Outlier-robust convex relaxation (clarabel SOCP).
    Convex,
    /// The file's vertices.
    Vertices,
}

/// Robust choices for loop edges.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum RobustArg {
    /// Least squares.
    None,
    /// Huber kernel.
    Huber,
    /// Cauchy kernel.
    Cauchy,
    /// Geman-McClure kernel.
    GemanMcclure,
    /// Dynamic covariance scaling.
    Dcs,
    /// Graduated non-convexity (Geman-McClure).
    Gnc,
}

/// Residual weighting.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum WeightingArg {
    /// SE-Sync isotropic (reaches the published optima).
    Isotropic,
    /// SE-Sync chordal residual (exact objective, slower convergence).
    Chordal,
    /// Full g2o information (χ²).
    Full,
}

/// Optimise a g2o pose graph (SE(2) or SE(3)).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input g2o file.
    pub input: PathBuf,
    /// Write the optimised graph here (g2o).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Initial estimate.
    #[arg(long, value_enum, default_value = "chordal")]
    pub init: Init,
    /// Robust treatment of loop edges.
    #[arg(long, value_enum, default_value = "none")]
    pub robust: RobustArg,
    /// Robust threshold c² on the squared whitened residual (default: χ² 99% quantile).
    #[arg(long)]
    pub threshold: Option<f64>,
    /// Residual weighting.
    #[arg(long, value_enum, default_value = "isotropic")]
    pub weighting: WeightingArg,
    /// Most solver iterations.
    #[arg(long, default_value_t = 100)]
    pub max_iterations: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs the subcommand.
pub fn run(args: Args) -> Result<()> {
    let (mut graph, report) = read_g2o_with_report(&args.input)?;
    if let Some(w) = report.warning() {
        eprintln!("warning: {w}");
    }
    let dof = match graph {
        G2oGraph::Se2(_) => 3,
        G2oGraph::Se3(_) => 6,
    };
    let c2 = args.threshold.unwrap_or_else(|| chi2_99(dof));
    let robust = match args.robust {
        RobustArg::None => Robust::None,
        RobustArg::Huber => Robust::Kernel(RobustKernel::Huber(c2)),
        RobustArg::Cauchy => Robust::Kernel(RobustKernel::Cauchy(c2)),
        RobustArg::GemanMcclure => Robust::Kernel(RobustKernel::GemanMcClure(c2)),
        RobustArg::Dcs => Robust::Kernel(RobustKernel::Dcs(c2)),
        RobustArg::Gnc => Robust::Gnc(GncParams {
            threshold: c2,
            mu_step: 1.4,
            inner_iterations: 3,
        }),
    };
    let params = SolverParams {
        weighting: match args.weighting {
            WeightingArg::Isotropic => Weighting::Isotropic,
            WeightingArg::Chordal => Weighting::Chordal,
            WeightingArg::Full => Weighting::FullInformation,
        },
        max_iterations: args.max_iterations,
        robust,
        ..SolverParams::default()
    };
    let init = match args.init {
        Init::Chordal => InitMethod::Chordal,
        Init::Odometry => InitMethod::Odometry,
        Init::Convex => InitMethod::RobustConvex,
        Init::Vertices => InitMethod::Keep,
    };
    let summary = optimize_g2o(&mut graph, init, &params)?;
    if let Some(out) = &args.out {
        write_g2o(out, &graph).with_context(|| format!("writing {}", out.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!(
            "{}: {} nodes, {} edges",
            args.input.display(),
            summary.nodes,
            summary.edges
        );
        println!("initial_objective {:.6}", summary.initial_objective);
        println!("final_objective   {:.6}", summary.final_objective);
        println!(
            "chi2              {:.6} (initial {:.6})",
            summary.chi2, summary.initial_chi2
        );
        println!("iterations        {}", summary.iterations);
        println!(
            "seconds           {:.4} (init {:.4}, solve {:.4})",
            summary.seconds, summary.init_seconds, summary.solve_seconds
        );
        println!(
            "rejected_edges    {} {:?}",
            summary.rejected_edges.len(),
            summary.rejected_edges
        );
    }
    Ok(())
}
