//! `flowloop train-vpr`: trains the ASHT-KD teachers and students on synthetic day / dusk /
//! night / winter renders of the city, with checkpoints, resume and a provenance file.

use anyhow::{Context, Result, bail};
use flowloop::input::FrameImage;
use flowloop::place_recognition::learned::session::{
    Progress, RunOptions, RunSummary, train_student, train_teachers,
};
use flowloop::place_recognition::learned::{
    KdMode, LearnedDescriber, MixedSource, PlaceBank, PlaceSource, TeacherSet, TrainParams,
    VprNetConfig, load_networks,
};
use flowloop::place_recognition::{
    DUPLICATE_GRAY_LEVELS, distinguishable_queries, evaluate_recall_on, load_images,
};
use flowloop::place_recognition::{Describer, PlaceError, RawDescriptor};
use flowloop_synth::{Condition, TrajectoryKind};
use flowloop_train::places::{SynthPlaces, Traversals, synth_place_bank, synth_traversals};
use std::path::PathBuf;
use std::time::Instant;

/// Which phase to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Phase {
    /// Train the teachers.
    Teachers,
    /// Train a student against the saved teachers.
    Student,
    /// Teachers, then the student.
    All,
}

/// Arguments of `flowloop train-vpr`.
#[derive(clap::Args)]
pub struct Args {
    /// Output folder (weights, checkpoints, logs, provenance.json).
    #[arg(long)]
    out: PathBuf,
    /// Phase to run.
    #[arg(long, value_enum, default_value = "all")]
    phase: Phase,
    /// Number of teachers.
    #[arg(long, default_value_t = 3)]
    teachers: usize,
    /// Teachers the student learns from (the first N; 1 = the single-teacher ablation).
    #[arg(long)]
    use_teachers: Option<usize>,
    /// KD terms of the student: full, soft, hard, none.
    #[arg(long, default_value = "full")]
    kd: KdMode,
    /// Name of the student run and weight file (`<name>.safetensors`).
    #[arg(long, default_value = "student")]
    name: String,
    /// Teacher training steps.
    #[arg(long, default_value_t = 1500)]
    teacher_steps: usize,
    /// Student training steps.
    #[arg(long, default_value_t = 1500)]
    student_steps: usize,
    /// Places per batch.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Training places rendered (each under four conditions).
    #[arg(long, default_value_t = 1500)]
    places: usize,
    /// Learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Seed of initialisation and sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue from the checkpoints in `--out`.
    #[arg(long)]
    resume: bool,
    /// Checkpoint every N steps.
    #[arg(long, default_value_t = 100)]
    checkpoint_every: usize,
    /// Evaluate (synthetic day vs night recall@1) every N steps (0: at the end only).
    #[arg(long, default_value_t = 250)]
    eval_every: usize,
    /// Frames of the held-out day / night evaluation route.
    #[arg(long, default_value_t = 300)]
    eval_frames: usize,
    /// Real training pairs: database images of a traversal (file order = place order), the
    /// well-lit views. Needs `--real-queries`.
    #[arg(long, requires = "real_queries")]
    real_database: Option<PathBuf>,
    /// Real training pairs: query images of another traversal of the same route, the hard
    /// views.
    #[arg(long, requires = "real_database")]
    real_queries: Option<PathBuf>,
    /// Train on real pairs `START..END` only (0-based file indices, `END` exclusive and
    /// optional); the others are held out and evaluated at the end. Default: all.
    #[arg(long)]
    real_train: Option<String>,
    /// Fraction of each batch drawn from the real pairs (the rest are synthetic places).
    #[arg(long, default_value_t = 0.5)]
    real_share: f64,
    /// Real pairs within this many files of each other are never in one batch (neighbouring
    /// frames are nearly the same view).
    #[arg(long, default_value_t = 1)]
    real_exclusion: usize,
    /// Random translation of the hard real view, pixels (0: none).
    #[arg(long, default_value_t = 0)]
    real_shift: usize,
    /// Random zoom of each real view, up to `1 + Z` (0: none; see `PlaceBank::max_zoom`).
    #[arg(long, default_value_t = 0.0)]
    real_zoom: f32,
    /// Mirror real places left-right at random (both views), doubling the real bank.
    #[arg(long)]
    real_flip: bool,
    /// Start the student from these weights (fine-tuning), e.g. `weights/vpr/student.safetensors`.
    #[arg(long)]
    init_student: Option<PathBuf>,
    /// Start the teachers from these weights (fine-tuning), e.g.
    /// `weights/vpr/teachers.safetensors`; it must hold `--teachers` teachers.
    #[arg(long)]
    init_teachers: Option<PathBuf>,
}

/// Real aligned pairs: the training bank of the selected pairs and the held-out rest.
struct RealPairs {
    bank: PlaceBank,
    train: usize,
    held_out: Option<(Vec<FrameImage>, Vec<FrameImage>)>,
}

fn real_pairs(args: &Args, h: usize, w: usize) -> Result<Option<RealPairs>> {
    let (Some(db_dir), Some(q_dir)) = (&args.real_database, &args.real_queries) else {
        return Ok(None);
    };
    let db = load_images(db_dir)?;
    let q = load_images(q_dir)?;
    if db.len() != q.len() {
        bail!(
            "{} has {} images, {} has {}: real pairs need aligned folders",
            db_dir.display(),
            db.len(),
            q_dir.display(),
            q.len()
        );
    }
    let range = match &args.real_train {
        Some(text) => crate::vpr_eval::parse_range(text)?,
        None => 0..db.len(),
    };
    let range = range.start..range.end.min(db.len());
    if range.is_empty() {
        bail!("--real-train selects none of the {} real pairs", db.len());
    }
    let (mut held_db, mut held_q) = (Vec::new(), Vec::new());
    let (mut train_db, mut train_q) = (Vec::new(), Vec::new());
    for (i, (d, qq)) in db.into_iter().zip(q).enumerate() {
        if range.contains(&i) {
            train_db.push(d);
            train_q.push(qq);
        } else {
            held_db.push(d);
            held_q.push(qq);
        }
    }
    let n = train_db.len();
    let mut bank = PlaceBank::from_aligned(&train_db, &train_q, h, w)?;
    bank.max_shift = args.real_shift;
    bank.max_zoom = args.real_zoom;
    bank.flip = args.real_flip;
    bank.exclusion = args.real_exclusion;
    Ok(Some(RealPairs {
        bank,
        train: n,
        held_out: (!held_db.is_empty()).then_some((held_db, held_q)),
    }))
}

/// Held-out evaluation data: a `loop` route through another city, day database and night
/// queries half a step along.
fn eval_data(frames: usize) -> Result<Traversals> {
    Ok(synth_traversals(
        1001,
        7,
        TrajectoryKind::Loop,
        frames,
        128,
        64,
        Condition::Day,
        Condition::Night,
    )?)
}

fn print_progress(p: &Progress) {
    if p.step.is_multiple_of(10) || p.step == p.steps || !p.eval.is_empty() {
        let ev: Vec<String> = p
            .eval
            .iter()
            .map(|(n, r)| format!("{n} R@1 {r:.3}"))
            .collect();
        eprintln!(
            "[{}] step {}/{} loss {:.4} (match {:.4} pos {:.4} mutual {:.4} soft {:.4} hard {:.4}) lr {:.2e} {:.0}s {}",
            p.run,
            p.step,
            p.steps,
            p.losses.total,
            p.losses.matching,
            p.losses.positive,
            p.losses.mutual,
            p.losses.soft,
            p.losses.hard,
            p.lr,
            p.wall_s,
            ev.join(" ")
        );
    }
}

fn append_provenance(out: &std::path::Path, entry: serde_json::Value) -> Result<()> {
    let path = out.join("provenance.json");
    let mut all: Vec<serde_json::Value> = if path.exists() {
        let text = std::fs::read_to_string(&path).with_context(|| path.display().to_string())?;
        serde_json::from_str(&text).with_context(|| path.display().to_string())?
    } else {
        Vec::new()
    };
    all.push(entry);
    std::fs::write(&path, serde_json::to_string_pretty(&all)?)
        .with_context(|| path.display().to_string())?;
    Ok(())
}

/// Recall (tolerance 1) of every network of `weights` and of the raw baseline on the held-out
/// real pairs, printed and returned as JSON.
fn held_out_recall(
    weights: &std::path::Path,
    db: &[FrameImage],
    q: &[FrameImage],
) -> Result<serde_json::Value> {
    let (_, nets) = load_networks(weights)?;
    let mut models: Vec<Box<dyn Describer>> = vec![Box::new(RawDescriptor::default())];
    for (name, net) in nets {
        models.push(Box::new(LearnedDescriber::new(net, name)));
    }
    let keep = distinguishable_queries(db, 1, DUPLICATE_GRAY_LEVELS);
    let mut out = Vec::new();
    for m in &models {
        let r = evaluate_recall_on(m.as_ref(), db, q, 1, &keep)?;
        let [d1, d5, _] = r.distinguishable_recall.unwrap_or([f64::NAN; 3]);
        eprintln!(
            "held-out real pairs ({}): {} R@1 {:.3} R@5 {:.3}; the {} distinguishable: R@1 {d1:.3} \
             R@5 {d5:.3}",
            db.len(),
            r.model,
            r.recall_at_1,
            r.recall_at_5,
            r.distinguishable_queries
        );
        out.push(serde_json::to_value(&r)?);
    }
    Ok(serde_json::Value::Array(out))
}

/// Runs `flowloop train-vpr`.
pub fn run(args: Args) -> Result<()> {
    let started = Instant::now();
    let command: Vec<String> = std::env::args().collect();
    std::fs::create_dir_all(&args.out).with_context(|| args.out.display().to_string())?;
    let teacher_cfg = VprNetConfig::teacher();
    let student_cfg = VprNetConfig::student();
    let params = TrainParams {
        batch: args.batch,
        lr: args.lr,
        seed: args.seed,
        ..TrainParams::default()
    };
    let data = SynthPlaces {
        places: args.places,
        ..SynthPlaces::default()
    };
    eprintln!(
        "rendering {} training places x 4 conditions ...",
        data.places
    );
    let t0 = Instant::now();
    let mut bank = synth_place_bank(&data, teacher_cfg.input_height, teacher_cfg.input_width)?;
    eprintln!("  {:.1} s", t0.elapsed().as_secs_f64());
    let mut real = real_pairs(&args, teacher_cfg.input_height, teacher_cfg.input_width)?;
    if let Some(r) = &real {
        eprintln!(
            "{} real training pairs, {} of each batch of {}",
            r.train,
            ((args.batch as f64) * args.real_share).round(),
            args.batch
        );
    }
    eprintln!(
        "rendering the held-out day/night route ({} frames) ...",
        args.eval_frames
    );
    let held_out = eval_data(args.eval_frames)?;
    let keep = distinguishable_queries(&held_out.database, 1, DUPLICATE_GRAY_LEVELS);
    let eval = |d: &dyn Describer| -> Result<f64, PlaceError> {
        Ok(evaluate_recall_on(d, &held_out.database, &held_out.queries, 1, &keep)?.recall_at_1)
    };
    let mut source: Box<dyn PlaceSource + '_> = match real.as_mut() {
        Some(r) => Box::new(MixedSource {
            primary: &mut bank,
            secondary: &mut r.bank,
            share: args.real_share,
        }),
        None => Box::new(&mut bank),
    };
    let mut summaries: Vec<RunSummary> = Vec::new();
    let mut report = print_progress;

    if matches!(args.phase, Phase::Teachers | Phase::All) {
        let opts = RunOptions {
            out: args.out.clone(),
            steps: args.teacher_steps,
            params: params.clone(),
            checkpoint_every: args.checkpoint_every,
            eval_every: args.eval_every,
            resume: args.resume,
            init: args.init_teachers.clone(),
        };
        let mut teachers = TeacherSet::new(&teacher_cfg, args.teachers, args.seed)?;
        let s = train_teachers(
            &mut teachers,
            &teacher_cfg,
            source.as_mut(),
            &opts,
            Some(&eval),
            &mut report,
        )?;
        summaries.push(s);
    }
    if matches!(args.phase, Phase::Student | Phase::All) {
        let path = args.out.join("teachers.safetensors");
        let (tcfg, nets) = load_networks(&path)?;
        let k = args.use_teachers.unwrap_or(nets.len()).min(nets.len());
        if k == 0 && args.kd != KdMode::None {
            bail!("--use-teachers 0 needs --kd none");
        }
        let used: Vec<_> = nets.into_iter().take(k).map(|(_, n)| n).collect();
        let opts = RunOptions {
            out: args.out.clone(),
            steps: args.student_steps,
            params: params.clone(),
            checkpoint_every: args.checkpoint_every,
            eval_every: args.eval_every,
            resume: args.resume,
            init: args.init_student.clone(),
        };
        let (s, st) = train_student(
            &args.name,
            &student_cfg,
            &tcfg,
            &used,
            args.kd,
            source.as_mut(),
            &opts,
            Some(&eval),
            &mut report,
        )?;
        eprintln!("importance softmax(phi) per layer: {:?}", st.importance()?);
        summaries.push(s);
    }
    drop(source);
    for s in &summaries {
        let real_eval = match real.as_ref().and_then(|r| r.held_out.as_ref()) {
            Some((db, q)) => held_out_recall(&s.weights, db, q)?,
            None => serde_json::Value::Null,
        };
        append_provenance(
            &args.out,
            serde_json::json!({
                "artifact": s.weights,
                "run": s.run,
                "command": command.join(" "),
                "seed": args.seed,
                "steps": s.steps,
                "wall_s": s.wall_s,
                "kd": format!("{:?}", args.kd).to_lowercase(),
                "teachers": args.teachers,
                "use_teachers": args.use_teachers,
                "places": data,
                "params": s.params,
                "final_losses": s.final_losses,
                "eval_synthetic_day_vs_night_recall_at_1": s.eval,
                "eval_route": {"world_seed": 1001, "route_seed": 7, "trajectory": "loop",
                               "frames": args.eval_frames, "size": "128x64",
                               "database": "day", "queries": "night, half a step along"},
                "real_pairs": {
                    "database": args.real_database, "queries": args.real_queries,
                    "train_pairs": real.as_ref().map(|r| r.train), "train_range": args.real_train,
                    "share": args.real_share,
                    "shift_px": args.real_shift, "zoom": args.real_zoom, "flip": args.real_flip, "exclusion": args.real_exclusion,
                },
                "init_student": args.init_student,
                "init_teachers": args.init_teachers,
                "eval_real_held_out_tolerance_1": real_eval,
            }),
        )?;
        println!(
            "{}: {} steps in {:.0} s -> {}",
            s.run,
            s.steps,
            s.wall_s,
            s.weights.display()
        );
    }
    eprintln!("total {:.0} s", started.elapsed().as_secs_f64());
    Ok(())
}
