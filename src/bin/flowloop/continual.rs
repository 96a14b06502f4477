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
        let panels = report::plot_panels(&result, args.stage_n);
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
        print!("{}", report::tables(&result, &sessions));
    }
    Ok(())
}

mod report {
    use flowloop::eval::plot::{PALETTE, Panel, Series};
    use flowloop_continual::experiment::{ExperimentResult, StrategyResult};
    use flowloop_continual::sessions::SessionSet;
    use std::fmt::Write as _;

    /// Paper C's reported order, best first (section 5.2, figures 5 and 6).
    const PAPER_ORDER: [&str; 5] = ["replay", "mixup", "entropy", "rr", "us"];

    fn ordered(result: &ExperimentResult) -> Vec<&str> {
        let mut names: Vec<&str> = ["replay", "mixup", "entropy", "rr", "prior", "us"]
            .into_iter()
            .filter(|n| result.strategies.contains_key(*n))
            .collect();
        for k in result.strategies.keys() {
            if !names.contains(&k.as_str()) {
                names.push(k);
            }
        }
        names
    }

    /// A strategy x N table: a header row of `N=..`, then one row per strategy whose cells are
    /// `cell(strategy, n)`, right-aligned in `width` columns.
    fn strategy_table(
        s: &mut String,
        r: &ExperimentResult,
        names: &[&str],
        ns: &[usize],
        width: usize,
        cell: impl Fn(&StrategyResult, usize) -> String,
    ) {
        let _ = write!(s, "{:<9}", "strategy");
        for n in ns {
            let _ = write!(s, "{:>width$}", format!("N={n}"));
        }
        let _ = writeln!(s);
        for name in names {
            let st = &r.strategies[*name];
            let _ = write!(s, "{name:<9}");
            for &n in ns {
                let _ = write!(s, "{:>width$}", cell(st, n));
            }
            let _ = writeln!(s);
        }
    }

    pub fn tables(r: &ExperimentResult, sessions: &SessionSet) -> String {
        let mut s = String::new();
        let ns: Vec<usize> = {
            let mut v = r.config.samples.clone();
            v.sort_unstable();
            v.dedup();
            v
        };
        let names = ordered(r);
        let _ = writeln!(
            s,
            "\nsessions: {} training ({}), test `{}` ({}), embedding `{}` ({})",
            sessions.train.len(),
            {
                let mut c: Vec<&str> = sessions
                    .train
                    .iter()
                    .map(|t| t.condition.as_str())
                    .collect();
                c.dedup();
                c.join(" -> ")
            },
            sessions.test.name,
            sessions.test.condition,
            sessions.embedding.name,
            sessions.embedding.condition
        );
        let _ = writeln!(
            s,
            "{} scenarios x {} teachers, K = {} classes per robot, |C| = {}, {} test frames",
            r.config.scenarios, r.config.teachers, r.config.classes, r.num_classes, r.test_frames
        );

        let _ = writeln!(
            s,
            "\nTop-1 after the last stage vs knowledge-transfer cost N (pseudo samples per class), mean ± sd over scenarios"
        );
        strategy_table(&mut s, r, &names, &ns, 15, |st, n| {
            let m = st.top1_by_samples.get(&n).copied().unwrap_or(f64::NAN);
            let sd = st.top1_std.get(&n).copied().unwrap_or(f64::NAN);
            format!("{m:.3} ± {sd:.3}")
        });
        let rf = &r.reference;
        let _ = writeln!(
            s,
            "References: student alone (stage 0) {:.3}; joint training on all {} robots' data {:.3}; ceiling (test frames in classes some robot knows) {:.3}",
            rf.student_top1,
            r.config.teachers + 1,
            rf.joint_top1,
            rf.known_fraction
        );
        let _ = writeln!(
            s,
            "\nSamples sent by the {} teachers together (mean per scenario)",
            r.config.teachers
        );
        strategy_table(&mut s, r, &names, &ns, 10, |st, n| {
            format!(
                "{:.1}",
                st.transfer_cost.get(&n).copied().unwrap_or(f64::NAN)
            )
        });

        let _ = writeln!(
            s,
            "\nTop-1 after each stage (0 = student alone, i = after teacher i)"
        );
        for n in &ns {
            let _ = writeln!(s, "  N = {n}");
            for name in &names {
                let st = &r.strategies[*name];
                if let Some(v) = st.top1_by_stage.get(n) {
                    let line: Vec<String> = v.iter().map(|a| format!("{a:.3}")).collect();
                    let _ = writeln!(s, "    {name:<9}{}", line.join("  "));
                }
            }
        }

        let _ = writeln!(
            s,
            "\nForgetting on the student's original classes: top-1 on them at stage 0 minus after the last stage"
        );
        strategy_table(&mut s, r, &names, &ns, 10, |st, n| {
            format!("{:.3}", st.forgetting.get(&n).copied().unwrap_or(f64::NAN))
        });

        let _ = writeln!(
            s,
            "\nOrder by top-1 at each N (paper C: replay >= mixup >= entropy >= rr > us)"
        );
        for n in &ns {
            let mut v: Vec<(&str, f64)> = names
                .iter()
                .map(|k| {
                    (
                        *k,
                        r.strategies[*k]
                            .top1_by_samples
                            .get(n)
                            .copied()
                            .unwrap_or(f64::NAN),
                    )
                })
                .collect();
            v.sort_by(|a, b| b.1.total_cmp(&a.1));
            let order: Vec<String> = v.iter().map(|(k, a)| format!("{k} {a:.3}")).collect();
            let pairs: Vec<String> = PAPER_ORDER
                .windows(2)
                .filter_map(|w| {
                    let a = r.strategies.get(w[0])?.top1_by_samples.get(n)?;
                    let b = r.strategies.get(w[1])?.top1_by_samples.get(n)?;
                    let holds = if w[1] == "us" { a > b } else { a >= b };
                    Some(format!(
                        "{}{}{}: {}",
                        w[0],
                        if w[1] == "us" { ">" } else { ">=" },
                        w[1],
                        if holds { "yes" } else { "no" }
                    ))
                })
                .collect();
            let _ = writeln!(s, "  N={n:<3} {}", order.join(" > "));
            if !pairs.is_empty() {
                let _ = writeln!(s, "         {}", pairs.join(", "));
            }
        }

        let t = &r.timing;
        let _ = writeln!(
            s,
            "\nTimings: {} supervised trainings {:.2} s each, {} distillations {:.2} s each; {:.1} µs per teacher query; total {:.1} s",
            t.supervised_trainings,
            t.supervised_train_s,
            t.distill_trainings,
            t.distill_train_s,
            t.us_per_query,
            t.total_s
        );
        let per: Vec<String> = t
            .ms_per_pseudo_sample
            .iter()
            .map(|(k, v)| format!("{k} {v:.3}"))
            .collect();
        let _ = writeln!(s, "ms per pseudo sample from a teacher: {}", per.join(", "));
        s
    }

    pub fn plot_panels(r: &ExperimentResult, stage_n: Option<usize>) -> [Panel; 2] {
        let names = ordered(r);
        let mut ns = r.config.samples.clone();
        ns.sort_unstable();
        ns.dedup();
        let color = |k: &str| match k {
            "replay" => PALETTE[3],
            "mixup" => PALETTE[4],
            "entropy" => PALETTE[2],
            "rr" => PALETTE[0],
            "prior" => PALETTE[5],
            "us" => PALETTE[7],
            _ => PALETTE[1],
        };
        let mut series: Vec<Series> = names
            .iter()
            .map(|k| Series {
                label: (*k).to_string(),
                color: color(k),
                points: r.strategies[*k]
                    .top1_by_samples
                    .iter()
                    .map(|(&n, &v)| (n as f64, v))
                    .collect(),
            })
            .collect();
        if let (Some(&lo), Some(&hi)) = (ns.first(), ns.last()) {
            series.push(Series {
                label: "joint (all data)".into(),
                color: PALETTE[6],
                points: vec![
                    (lo as f64, r.reference.joint_top1),
                    (hi as f64, r.reference.joint_top1),
                ],
            });
        }
        let a = Panel {
            title: "top-1 vs transfer cost".into(),
            x_label: "N per class".into(),
            y_label: "top-1 after last stage".into(),
            log_x: true,
            x_ticks: ns.iter().map(|&n| n as f64).collect(),
            series,
        };
        let n_stage = stage_n.unwrap_or_else(|| ns.last().copied().unwrap_or(1));
        let b = Panel {
            title: format!("top-1 by stage, N={n_stage}"),
            x_label: "stage".into(),
            y_label: "top-1".into(),
            log_x: false,
            x_ticks: (0..=r.config.teachers).map(|t| t as f64).collect(),
            series: names
                .iter()
                .filter_map(|k| {
                    let v = r.strategies[*k].top1_by_stage.get(&n_stage)?;
                    Some(Series {
                        label: (*k).to_string(),
                        color: color(k),
                        points: v.iter().enumerate().map(|(i, &a)| (i as f64, a)).collect(),
                    })
                })
                .collect(),
        };
        [a, b]
    }
}
