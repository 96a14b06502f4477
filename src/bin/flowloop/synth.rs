//! `flowloop synth`: render a synthetic sequence with ground truth in the TartanAir layout.

use anyhow::{Context, Result};
use flowloop_synth::{Condition, SynthConfig, TrajectoryKind, write_tartanair};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `flowloop synth`.
#[derive(clap::Args)]
pub struct Args {
    /// Output directory (created if missing; existing files are overwritten).
    #[arg(long)]
    out: std::path::PathBuf,
    /// Camera trajectory: loop, figure8, fast, drive or stopgo (drive with stops).
    #[arg(long, default_value = "loop")]
    trajectory: TrajectoryKind,
    /// Number of frames.
    #[arg(long, default_value_t = SynthConfig::default().frames)]
    frames: usize,
    /// Appearance: day, dusk, night or winter.
    #[arg(long, default_value = "day")]
    condition: Condition,
    /// Image width in pixels.
    #[arg(long, default_value_t = SynthConfig::default().width)]
    width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = SynthConfig::default().height)]
    height: u32,
    /// Seed of the world, route and sensor noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Horizontal field of view in degrees (90 gives fx = W/2).
    #[arg(long, default_value_t = 90.0)]
    hfov: f64,
}

/// Runs `flowloop synth`.
pub fn run(args: Args) -> Result<()> {
    let config = SynthConfig {
        trajectory: args.trajectory,
        frames: args.frames,
        condition: args.condition,
        width: args.width,
        height: args.height,
        seed: args.seed,
        hfov_deg: args.hfov,
    };
    config.validate()?;
    let bar = ProgressBar::new(config.frames as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )?
        .progress_chars("=> "),
    );
    bar.set_prefix(format!(
        "synth {} {} {}x{}",
        config.trajectory, config.condition, config.width, config.height
    ));
    let summary = write_tartanair(&config, &args.out, |done, _| bar.set_position(done as u64))
        .with_context(|| format!("writing synthetic sequence to {}", args.out.display()))?;
    bar.finish_and_clear();
    println!(
        "wrote {} frames ({}x{}, {} {}, seed {}) to {} in {:.1} s ({:.1} frames/s)",
        summary.frames,
        config.width,
        config.height,
        config.trajectory,
        config.condition,
        config.seed,
        summary.dir.display(),
        summary.seconds,
        summary.frames as f64 / summary.seconds.max(1e-9),
    );
    println!(
        "path {:.1} m, last-to-first camera distance {:.2} m, median flow {:.1} px, {:.1} % of flow pixels valid",
        summary.path_length,
        summary.start_end_distance,
        summary.median_flow,
        100.0 * summary.valid_fraction
    );
    Ok(())
}
