//! The `flowloop` command-line tool: a thin shell over the library.
//!
//! Each subcommand lives in its own module with an `Args` struct and a `run(args)` function.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod continual;
mod eval;
#[cfg(feature = "learned")]
mod flow;
#[cfg(feature = "mcap")]
mod mcap_info;
mod pgo;
mod run;
mod synth;
#[cfg(feature = "learned")]
mod train;
#[cfg(feature = "learned")]
mod train_vpr;
mod vpr_eval;

/// flowloop: visual odometry and loop-closure SLAM front end.
#[derive(Parser)]
#[command(name = "flowloop", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the SLAM pipeline on a dataset.
    Run(run::Args),
    /// Render a synthetic sequence with ground truth in the TartanAir layout.
    Synth(synth::Args),
    /// Evaluate an estimated trajectory against ground truth (APE, RPE, KITTI drift, TartanAir).
    Eval(eval::Args),
    /// Estimate the optical flow (and relative pose) of an image pair with the learned network.
    #[cfg(feature = "learned")]
    Flow(flow::Args),
    /// Train the learned flow network and triple head on synthetic data.
    #[cfg(feature = "learned")]
    Train(train::Args),
    /// Optimise a g2o pose graph and print the SE-Sync objective, chi-square and rejected loops.
    Pgo(pgo::Args),
    /// Recall@1/5/10 of place recognizers on aligned database / query image folders.
    VprEval(vpr_eval::Args),
    /// Train the distilled place recognizer (teachers and student) on synthetic renders.
    #[cfg(feature = "learned")]
    TrainVpr(train_vpr::Args),
    /// List the topics, message types, encodings and counts of an MCAP bag.
    #[cfg(feature = "mcap")]
    McapInfo(mcap_info::Args),
    /// Continual multi-robot place learning from black-box teachers (paper C experiment).
    Continual(continual::Args),
}

/// Restores SIGPIPE's default action, which the Rust runtime sets to "ignore": then a
/// command whose output goes to a closed pipe (`flowloop eval ... | head -1`) ends quietly, as
/// other Unix tools do, instead of panicking in `println!` on the broken pipe. Files written
/// so far are kept (trajectories are written as a run goes).
#[cfg(unix)]
#[allow(unsafe_code)]
fn default_sigpipe() {
    // SAFETY: `signal` with `SIG_DFL` is async-signal-safe and sets a valid disposition; it
    // runs first in `main`, before any thread exists that could race on the disposition.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() {
    #[cfg(unix)]
    default_sigpipe();
    let cli = Cli::parse();
    if matches!(cli.command, Command::Run(_)) {
        one_frame_per_thread();
    }
    let result: Result<()> = match cli.command {
        Command::Run(a) => run::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Eval(a) => eval::run(a),
        #[cfg(feature = "learned")]
        Command::Flow(a) => flow::run(a),
        #[cfg(feature = "learned")]
        Command::Train(a) => train::run(a),
        Command::Pgo(a) => pgo::run(a),
        Command::VprEval(a) => vpr_eval::run(a),
        #[cfg(feature = "learned")]
        Command::TrainVpr(a) => train_vpr::run(a),
        #[cfg(feature = "mcap")]
        Command::McapInfo(a) => mcap_info::run(a),
        Command::Continual(a) => continual::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// `flowloop run`'s network runs one frame per thread (the flow prior's workers), so candle's
/// element-wise operations run on the calling thread: candle's own process-wide pool would
/// serialise the workers and spin between operations (28 % of a flow-guided KITTI run's
/// samples in `perf`). `RAYON_NUM_THREADS` is pinned to the core count, which is rayon's default
/// anyway, because candle otherwise re-reads `/proc/cpuinfo` for every matrix product. A
/// variable the user set is kept.
#[allow(unsafe_code)]
fn one_frame_per_thread() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    for (name, value) in [("CANDLE_NUM_THREADS", 1), ("RAYON_NUM_THREADS", cores)] {
        if std::env::var_os(name).is_none() {
            // SAFETY: called at the start of `main`, before any other thread exists, so
            // nothing reads or writes the environment concurrently.
            unsafe { std::env::set_var(name, value.to_string()) };
        }
    }
}
