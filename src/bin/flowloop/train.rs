//! `flowloop train`: dual-task training of the flow network and triple head on synthetic data.
//!
//! Writes `OUT` (inference weights), `OUT.ckpt` (parameters + AdamW moments + step, for
//! `--resume`) every `--checkpoint-every` steps and at the end, and appends one JSON line per
//! logged step / evaluation to `OUT.log.jsonl`.

use anyhow::{Context, Result, bail};
use candle_core::Device;
use flowloop::heads::{ModelConfig, TrainConfig, Trainer, TrainingData, read_flow_pairs};
use flowloop_train::monitor::RouteMonitor;
use flowloop_train::{SynthData, SynthDataConfig};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Arguments of `flowloop train`.
#[derive(clap::Args)]
pub struct Args {
    /// Network preset (`tiny` or `paper`).
    #[arg(long, default_value = "tiny")]
    preset: String,
    /// Total training steps (the learning-rate schedule spans them).
    #[arg(long)]
    steps: u64,
    /// Output weight file (safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Continue from `OUT.ckpt` (exactly: same data, same optimiser state).
    #[arg(long)]
    resume: bool,
    /// Seed of the initialisation and of the data sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Peak learning rate.
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    /// Warm-up steps.
    #[arg(long, default_value_t = 500)]
    warmup: u64,
    /// VO pairs per step.
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// VO image sizes, comma separated `WxH` (multiples of 8), cycled per step.
    #[arg(long, default_value = "160x120")]
    sizes: String,
    /// Places per place batch (0 disables the place loss) and views per place.
    #[arg(long, default_value_t = 4)]
    places: usize,
    /// Views per place.
    #[arg(long, default_value_t = 3)]
    views: usize,
    /// Decoder iterations during training.
    #[arg(long, default_value_t = 4)]
    iters: usize,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 200)]
    checkpoint_every: u64,
    /// Steps between evaluations on held-out synthetic pairs.
    #[arg(long, default_value_t = 1000)]
    eval_every: u64,
    /// Steps between log lines.
    #[arg(long, default_value_t = 10)]
    log_every: u64,
    /// Threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Layered (FlyingChairs-style) flow-only pairs per step, at the VO size.
    #[arg(long, default_value_t = 0)]
    layered: usize,
    /// Probability that a training pair is converted to grey (as KITTI's grayscale cameras).
    #[arg(long, default_value_t = 0.0)]
    grayscale: f64,
    /// Start from these weights (fine-tuning: fresh optimiser and schedule).
    #[arg(long, conflicts_with = "resume")]
    init: Option<PathBuf>,
    /// Number of training worlds (seeds 0..N).
    #[arg(long, default_value_t = 6)]
    worlds: u64,
    /// Multiplier of the layered pairs' displacement ranges (0.5: FlyingChairs-like).
    #[arg(long, default_value_t = 1.0)]
    layered_scale: f64,
    /// Pre-rendered views that texture the layered pairs (0: two ray-cast views per pair).
    #[arg(long, default_value_t = 0)]
    layered_bank: usize,
    /// A folder of photographs that also texture the layered pairs (repeatable).
    #[arg(long = "layered-photos", value_name = "DIR")]
    layered_photos: Vec<PathBuf>,
    /// A folder of ground-truth flow pairs (`NAME-img0`, `NAME-img1`, `NAME-gt.flo`, as
    /// FlyingChairs) whose EPE every evaluation also logs, per pair, at the pairs' own size.
    /// A monitor only: nothing in training reads it.
    #[arg(long, value_name = "DIR")]
    eval_flo: Option<PathBuf>,
    /// World seeds of the synthetic `fast` route (150 frames at 320x240, the network at
    /// 160x120, true step lengths) whose Sim(3) ATE with the current weights as the learned
    /// odometry's flow prior every evaluation also logs, comma separated (paper A's
    /// large-displacement case). A monitor only.
    #[arg(long, value_name = "SEEDS", value_delimiter = ',')]
    eval_route_seeds: Vec<u64>,
    /// VO ground truth longer than this (pixels) is not trained on.
    #[arg(long)]
    max_flow: Option<f32>,
    /// Loss weights `flow,pose,place` (paper A: 0.05,1,1).
    #[arg(long, default_value = "0.05,1,1")]
    loss_weights: String,
    /// Keep the pose and place losses out of the shared backbone (detached head inputs).
    #[arg(long)]
    isolate_heads: bool,
    /// Normalise the flow loss per pair by its mean displacement.
    #[arg(long)]
    normalised_flow_loss: bool,
    /// Device: `cpu`, or `cuda` (CUDA device 0; needs a build with the `cuda` feature).
    #[arg(long, default_value = "cpu")]
    device: String,
}

fn parse_weights(s: &str) -> Result<[f64; 3]> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| {
            t.trim()
                .parse::<f64>()
                .with_context(|| format!("--loss-weights: `{t}` is not a number"))
        })
        .collect::<Result<_>>()?;
    match v[..] {
        [a, b, c] if v.iter().all(|x| x.is_finite() && *x >= 0.0) => Ok([a, b, c]),
        _ => bail!("--loss-weights needs three finite non-negative numbers, got `{s}`"),
    }
}

fn with_suffix(p: &Path, suffix: &str) -> PathBuf {
    let mut s = p.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

fn parse_sizes(s: &str) -> Result<Vec<[u32; 2]>> {
    s.split(',')
        .map(|t| {
            let (w, h) = crate::flow::parse_size(t.trim()).map_err(anyhow::Error::msg)?;
            Ok([w, h])
        })
        .collect()
}

/// Runs `flowloop train`.
pub fn run(args: Args) -> Result<()> {
    for (name, v) in [
        ("--log-every", args.log_every),
        ("--checkpoint-every", args.checkpoint_every),
        ("--eval-every", args.eval_every),
    ] {
        if v == 0 {
            bail!("{name} must be at least 1");
        }
    }
    let loss_weights = parse_weights(&args.loss_weights)?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    if let Some(t) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .context("configuring the thread pool")?;
    }
    let device = match args.device.as_str() {
        "cpu" => Device::Cpu,
        "cuda" => Device::new_cuda(0)
            .context("--device cuda: CUDA device 0 (build with `--features cuda`)")?,
        other => bail!("--device must be `cpu` or `cuda`, got `{other}`"),
    };
    let ckpt = with_suffix(&args.out, ".ckpt");
    let log_path = with_suffix(&args.out, ".log.jsonl");
    let model = ModelConfig::preset(&args.preset)?;
    let mut trainer = if args.resume {
        if !ckpt.exists() {
            bail!("--resume: no checkpoint at {}", ckpt.display());
        }
        let t = Trainer::resume(&ckpt, Some(args.steps), &device)?;
        if t.net().config() != &model {
            bail!(
                "{} was trained with another preset than `{}`",
                ckpt.display(),
                args.preset
            );
        }
        t
    } else {
        let cfg = TrainConfig {
            steps: args.steps,
            lr: args.lr,
            warmup: args.warmup.min(args.steps / 10 + 1),
            iters: args.iters,
            seed: args.seed,
            weights: loss_weights,
            isolate_heads: args.isolate_heads,
            normalised_flow_loss: args.normalised_flow_loss,
            ..TrainConfig::default()
        };
        match &args.init {
            Some(w) => Trainer::init_from(w, &model, &cfg, &device)
                .with_context(|| format!("--init {}", w.display()))?,
            None => Trainer::new(&model, &cfg, &device)?,
        }
    };
    let data_cfg = SynthDataConfig {
        seed: trainer.config().seed,
        train_worlds: (0..args.worlds).collect(),
        sizes: parse_sizes(&args.sizes)?,
        pairs: args.batch,
        layered_pairs: args.layered,
        layered_scale: args.layered_scale,
        layered_bank: args.layered_bank,
        layered_photos: args.layered_photos.clone(),
        max_flow: args.max_flow,
        grayscale: args.grayscale,
        places: args.places,
        views: args.views,
        ..SynthDataConfig::default()
    };
    eprintln!(
        "flowloop train: preset {} ({} parameters), steps {}..{}, data {:?}",
        args.preset,
        trainer.params().num_parameters(),
        trainer.step(),
        args.steps,
        data_cfg
    );
    let mut data = SynthData::new(data_cfg.clone())?;
    let monitor_pairs = match &args.eval_flo {
        Some(dir) => read_flow_pairs(dir)?,
        None => Vec::new(),
    };
    let route_monitor = (!args.eval_route_seeds.is_empty())
        .then(|| RouteMonitor::fast(args.eval_route_seeds.clone()));
    let route_weights = args.out.with_extension("route.safetensors");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let command: Vec<String> = std::env::args().collect();
    writeln!(
        log,
        "{}",
        serde_json::json!({"event": "start", "step": trainer.step(), "command": command.join(" "),
            "train": trainer.config(), "data": data_cfg})
    )?;
    let bar = ProgressBar::new(args.steps);
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} ({per_sec}, eta {eta}) {msg}",
        )
        .map_err(anyhow::Error::msg)?,
    );
    bar.set_position(trainer.step());
    let save = |t: &Trainer| -> Result<()> {
        t.save_checkpoint(&ckpt)?;
        let meta = vec![
            ("flowloop.steps".to_string(), t.step().to_string()),
            ("flowloop.seed".to_string(), t.config().seed.to_string()),
            (
                "flowloop.train_seconds".to_string(),
                format!("{:.0}", t.elapsed_s()),
            ),
            ("flowloop.command".to_string(), command.join(" ")),
        ];
        t.save_weights(&args.out, &meta)?;
        Ok(())
    };
    let mut avg = [0.0f64; 4];
    let mut n_avg = 0.0;
    while trainer.step() < args.steps {
        let l = trainer.train_step(&mut data)?;
        for (a, v) in avg.iter_mut().zip([l.flow, l.pose, l.vpr, l.epe]) {
            *a += v;
        }
        n_avg += 1.0;
        bar.set_position(trainer.step());
        let s = trainer.step();
        if s % args.log_every == 0 || s == args.steps {
            let m: Vec<f64> = avg.iter().map(|a| a / n_avg).collect();
            bar.set_message(format!(
                "flow {:.3} pose {:.3} vpr {:.3} epe {:.2}px lr {:.1e}",
                m[0], m[1], m[2], m[3], l.lr
            ));
            writeln!(
                log,
                "{}",
                serde_json::json!({"event": "train", "step": s, "flow": m[0], "pose": m[1],
                    "vpr": m[2], "epe": m[3], "lr": l.lr, "grad_norm": l.grad_norm,
                    "mined": l.mined, "elapsed_s": trainer.elapsed_s()})
            )?;
            avg = [0.0; 4];
            n_avg = 0.0;
        }
        if s % args.checkpoint_every == 0 || s == args.steps {
            save(&trainer)?;
        }
        if s % args.eval_every == 0 || s == args.steps {
            let iters = trainer.net().config().flow.decoder.iters;
            let pairs = data.eval_pairs()?;
            let r = trainer.evaluate(&pairs, iters)?;
            let layered = trainer.evaluate_flow(&data.eval_flow_pairs()?, iters)?;
            let mut monitor = serde_json::Map::new();
            let mut line = String::new();
            for (name, pair) in &monitor_pairs {
                let e = trainer.evaluate_flow(std::slice::from_ref(pair), iters)?;
                line += &format!(", {name} EPE {:.3} (zero {:.3})", e.epe, e.zero_epe);
                monitor.insert(name.clone(), serde_json::json!(e));
            }
            bar.println(format!(
                "step {s}: held-out VO EPE {:.3} px (zero flow {:.3}), layered EPE {:.3} px \
                 (zero flow {:.3}), rotation {:.3} deg, translation direction {:.2} deg{line}",
                r.epe, r.zero_epe, layered.epe, layered.zero_epe, r.rot_deg, r.trans_dir_deg
            ));
            let mut event = serde_json::json!({"event": "eval", "step": s, "report": r,
                "layered": layered});
            if !monitor.is_empty() {
                event["monitor"] = serde_json::Value::Object(monitor);
            }
            if let Some(m) = &route_monitor {
                trainer.save_weights(&route_weights, &[])?;
                let routes = m.evaluate(&route_weights);
                std::fs::remove_file(&route_weights).ok();
                let routes = routes.context("the route monitor")?;
                let ates: Vec<String> = routes
                    .iter()
                    .map(|r| format!("seed {} {:.2} m", r.seed, r.ate_m))
                    .collect();
                bar.println(format!(
                    "step {s}: fast route Sim(3) ATE {}",
                    ates.join(", ")
                ));
                event["route"] = serde_json::json!(routes);
            }
            writeln!(log, "{event}")?;
        }
    }
    bar.finish();
    save(&trainer)?;
    eprintln!(
        "done: {} steps, {:.0} s of training; weights {} (checkpoint {}, log {})",
        trainer.step(),
        trainer.elapsed_s(),
        args.out.display(),
        ckpt.display(),
        log_path.display()
    );
    Ok(())
}
