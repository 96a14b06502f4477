//! `flowloop continual`: the multi-robot continual-learning experiment of paper C on synthetic
//! multi-session data (top-1 vs knowledge-transfer cost for each sampling strategy).

use anyhow::{Context, Result, bail};
use std::path::PathBuf;

/// Arguments of `flowloop continual`.
#[derive(clap::Args)]
pub struct Args {
    /// Strategies: `all` or a comma list of us, rr, entropy, replay, prior, mixup.
    #[arg(long, default_value = "all")]
    strategies: String,
    /// Student-teacher scenarios.
    #[arg(long, default_value_t = 6)]
    scenarios: usize,
    /// Teachers met in sequence.
    #[arg(long, default_value_t = 3)]
    teachers: usize,
    /// Place classes K per robot.
    #[arg(long, default_value_t = 10)]
    classes: usize,
    /// Pseudo samples per class N (comma list): the knowledge-transfer cost axis.
    #[arg(long, value_delimiter = ',', default_value = "1,2,5,10,20")]
    samples: Vec<usize>,
    /// Master seed of class choice, initialisation and sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the results as JSON on stdout (progress goes to stderr).
    #[arg(long)]
    json: bool,
    /// Also write the JSON results to this file (whatever `--json` says).
    #[arg(long)]
    save_json: Option<PathBuf>,
    /// Write the top-1 vs transfer-cost plot (PNG, or SVG for a `.svg` path).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Image descriptor under the class-probability-map embedding: `hog` (the gradient-histogram
    /// stand-in) or `raw` (the place-recognition module's thumbnail baseline).
    #[arg(long, default_value = "hog")]
    descriptor: String,
    /// Directory caching the rendered sessions' descriptors.
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Render even if a matching cache exists.
    #[arg(long)]
    no_cache: bool,
    /// Training sessions (robots' data).
    #[arg(long, default_value_t = 25)]
    sessions: usize,
    /// Frames per training session (3 m apart).
    #[arg(long, default_value_t = 600)]
    frames: usize,
    /// Frames of the test session.
    #[arg(long, default_value_t = 900)]
    test_frames: usize,
    /// Frames of each of the four passes (day, dusk, night, winter) of the embedding route.
    #[arg(long, default_value_t = 2000)]
    embedding_frames: usize,
    /// Render width, pixels.
    #[arg(long, default_value_t = 128)]
    width: u32,
    /// Render height, pixels.
    #[arg(long, default_value_t = 96)]
    height: u32,
    /// Seed of the synthetic world (the same world for every session).
    #[arg(long, default_value_t = 0)]
    world_seed: u64,
    /// Hidden width of every robot's MLP.
    #[arg(long, default_value_t = 4096)]
    hidden: usize,
    /// Training epochs per MLP.
    #[arg(long, default_value_t = 30)]
    epochs: usize,
    /// k of the sparse k-hot reciprocal-rank feature.
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// Replayed samples per class R of Mixup.
    #[arg(long, default_value_t = 1)]
    mixup_r: usize,
    /// Second panel of the plot: top-1 by stage at this N (default: the largest N).
    #[arg(long)]
    stage_n: Option<usize>,
}

/// Runs `flowloop continual`.
pub fn run(args: Args) -> Result<()> {
    use flowloop_continual::embedding::{GradientHistogram, ImageDescriptor, PlaceDescriber};
    use flowloop_continual::experiment::{ExperimentConfig, run_experiment};
    use flowloop_continual::mlp::MlpConfig;
    use flowloop_continual::sessions::PlaceDataset;
    use flowloop_continual::synth_data::{SynthSessionsConfig, load_or_render};
    use flowloop_continual::{SamplerConfig, Strategy};

    let strategies = Strategy::parse_list(&args.strategies)?;
    if args.samples.is_empty() {
        bail!("--samples needs at least one N");
    }
    let data_cfg = SynthSessionsConfig {
        world_seed: args.world_seed,
        sessions: args.sessions,
        frames: args.frames,
        test_frames: args.test_frames,
        embedding_frames: args.embedding_frames,
        width: args.width,
        height: args.height,
        ..Default::default()
    };
    let descriptor: Box<dyn ImageDescriptor> = match args.descriptor.as_str() {
        "hog" => Box::new(GradientHistogram::default()),
        "raw" => {
            let raw = flowloop::place_recognition::RawDescriptor::default();
            let name = format!("place-raw{}x{}", raw.width, raw.height);
            Box::new(PlaceDescriber::with_name(raw, name))
        }
        other => bail!("unknown descriptor `{other}` (hog, raw)"),
    };
    let cache = if args.no_cache {
        None
    } else {
        Some(
            args.cache
                .clone()
                .unwrap_or_else(|| std::env::temp_dir().join("flowloop-continual")),
        )
    };
    let t0 = std::time::Instant::now();
    let (sessions, from_cache) = load_or_render(
        &data_cfg,
        descriptor.as_ref(),
        cache.as_deref(),
        &mut |msg| eprintln!("{msg}"),
    )
    .context("building the multi-session data")?;
    let render_s = t0.elapsed().as_secs_f64();
    let data = PlaceDataset::build(&sessions, 10, args.k)?;
    let visited = {
        let mut c: Vec<usize> = data.test.labels.clone();
        c.sort_unstable();
        c.dedup();
        c.len()
    };
    eprintln!(
        "data: {} training sessions + test ({} frames, {visited} classes) + embedding ({} classes, top-1 {:.3} on test); {} in {render_s:.1} s; grid {:.0} x {:.0} m cells",
        data.train.len(),
        data.test.labels.len(),
        data.embedding_classes.len(),
        data.embedding_top1,
        if from_cache {
            "read from cache"
        } else {
            "rendered"
        },
        (data.grid.max[0] - data.grid.min[0]) / data.grid.cols as f64,
        (data.grid.max[1] - data.grid.min[1]) / data.grid.rows as f64,
    );

    let cfg = ExperimentConfig {
        strategies,
        scenarios: args.scenarios,
        teachers: args.teachers,
        classes: args.classes,
        samples: args.samples.clone(),
        seed: args.seed,
        mlp: MlpConfig {
            hidden: args.hidden,
            epochs: args.epochs,
            ..Default::default()
        },
        sampler: SamplerConfig {
            k: args.k,
            mixup_replay: args.mixup_r,
            ..Default::default()
        },
        ..Default::default()
    };
    let result = run_experiment(&data, &cfg, &mut |msg| eprintln!("{msg}"))?;

    if let Some(path) = &args.plot {
        let panels = flowloop_continual::report::plot_panels(&result, args.stage_n);
        flowloop::eval::plot::write_panels(path, &panels, 560, 420)?;
        eprintln!("plot written to {}", path.display());
    }
    if args.json || args.save_json.is_some() {
        let mut v = serde_json::to_value(&result)?;
        if let Some(obj) = v.as_object_mut() {
            obj.insert(
                "data".into(),
                serde_json::json!({
                    "training_sessions": data.train.len(),
                    "conditions": sessions.train.iter().map(|s| s.condition.clone()).collect::<Vec<_>>(),
                    "test_frames": data.test.labels.len(),
                    "test_classes": visited,
                    "embedding_classes": data.embedding_classes.len(),
                    "embedding_top1": data.embedding_top1,
                    "descriptor": descriptor.name(),
                    "render_or_load_s": render_s,
                    "from_cache": from_cache,
                }),
            );
        }
        let text = serde_json::to_string_pretty(&v)?;
        if let Some(path) = &args.save_json {
            flowloop::formats::create_parent_dirs(path)?;
            std::fs::write(path, &text).with_context(|| format!("writing {}", path.display()))?;
        }
        if args.json {
            println!("{text}");
        }
    }
    if !args.json {
        print!("{}", flowloop_continual::report::tables(&result, &sessions));
    }
    Ok(())
}
