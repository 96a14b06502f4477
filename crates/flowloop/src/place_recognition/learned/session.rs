//! Resumable training runs: the teacher phase and the student phase, each with periodic
//! checkpoints (`<name>.ckpt.safetensors` + `<name>.state.json`), a JSON-lines log
//! (`<name>.log.jsonl`), optional periodic evaluation and a final weight file.
//!
//! The optimiser's moment estimates are not checkpointed: a resumed run restarts AdamW's
//! moments (with the learning-rate schedule at the resumed step).

use super::train::{
    KdMode, PlaceSource, StepLosses, StudentTrainer, TeacherSet, TrainParams, optimizer,
    quantizer_step, rng, teacher_step,
};
use super::{LearnedDescriber, VprNet, VprNetConfig, save_weights};
use crate::formats::FormatError;
use crate::place_recognition::{Describer, PlaceError};
use candle_nn::{Optimizer, VarMap};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Evaluation hook: recall@1 of a describer on held-out data.
pub type EvalFn<'a> = &'a dyn Fn(&dyn Describer) -> Result<f64, PlaceError>;

/// One progress report.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Progress {
    /// Run name (`teachers`, `student`, `student-soft`, ...).
    pub run: String,
    /// Steps done.
    pub step: usize,
    /// Total steps.
    pub steps: usize,
    /// Losses of this step.
    pub losses: StepLosses,
    /// Learning rate used.
    pub lr: f64,
    /// Wall time since the (re)start, seconds, plus the time of earlier segments.
    pub wall_s: f64,
    /// Evaluation results at this step (name, recall@1), when evaluated.
    pub eval: Vec<(String, f64)>,
}

/// What a finished run reports.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunSummary {
    /// Run name.
    pub run: String,
    /// Steps trained in total.
    pub steps: usize,
    /// Wall time of all segments, seconds.
    pub wall_s: f64,
    /// Final losses.
    pub final_losses: StepLosses,
    /// Final evaluation (name, recall@1).
    pub eval: Vec<(String, f64)>,
    /// The weight file written.
    pub weights: PathBuf,
    /// Hyper-parameters.
    pub params: TrainParams,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct State {
    step: usize,
    wall_s: f64,
}

/// Options of a run.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Output folder.
    pub out: PathBuf,
    /// Steps.
    pub steps: usize,
    /// Hyper-parameters.
    pub params: TrainParams,
    /// Checkpoint every this many steps (0: only at the end).
    pub checkpoint_every: usize,
    /// Evaluate every this many steps (0: only at the end).
    pub eval_every: usize,
    /// Continue from the run's checkpoint if there is one.
    pub resume: bool,
    /// Start from these weights (fine-tuning) unless resuming from a checkpoint: a student file
    /// for a student run, a `teachers.safetensors` for a teacher run.
    pub init: Option<PathBuf>,
}

fn io(path: &Path, e: std::io::Error) -> PlaceError {
    FormatError::io(path, e).into()
}

/// Cosine decay from `lr` to `lr / 20` with a linear warm-up over the first 5% of the steps.
pub fn learning_rate(p: &TrainParams, step: usize, steps: usize) -> f64 {
    let warm = (steps / 20).max(1);
    if step < warm {
        return p.lr * (step + 1) as f64 / warm as f64;
    }
    let t = (step - warm) as f64 / (steps.saturating_sub(warm)).max(1) as f64;
    let min = p.lr / 20.0;
    min + 0.5 * (p.lr - min) * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
}

struct Run<'a> {
    name: String,
    opts: &'a RunOptions,
    state: State,
    log: std::fs::File,
    started: Instant,
}

impl<'a> Run<'a> {
    fn open(name: &str, opts: &'a RunOptions, varmap: &mut VarMap) -> Result<Self, PlaceError> {
        std::fs::create_dir_all(&opts.out).map_err(|e| io(&opts.out, e))?;
        let ckpt = opts.out.join(format!("{name}.ckpt.safetensors"));
        let state_path = opts.out.join(format!("{name}.state.json"));
        let mut state = State::default();
        if opts.resume && ckpt.exists() && state_path.exists() {
            varmap
                .load(&ckpt)
                .map_err(|e| PlaceError::Network(format!("{}: {e}", ckpt.display())))?;
            let text = std::fs::read_to_string(&state_path).map_err(|e| io(&state_path, e))?;
            state = serde_json::from_str(&text)
                .map_err(|e| FormatError::file(&state_path, e.to_string()))?;
        }
        let log_path = opts.out.join(format!("{name}.log.jsonl"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .map_err(|e| io(&log_path, e))?;
        Ok(Self {
            name: name.to_string(),
            opts,
            state,
            log,
            started: Instant::now(),
        })
    }

    fn wall(&self) -> f64 {
        self.state.wall_s + self.started.elapsed().as_secs_f64()
    }

    fn checkpoint(&mut self, varmap: &VarMap, step: usize) -> Result<(), PlaceError> {
        let ckpt = self
            .opts
            .out
            .join(format!("{}.ckpt.safetensors", self.name));
        let tmp = self.opts.out.join(format!("{}.ckpt.tmp", self.name));
        varmap
            .save(&tmp)
            .map_err(|e| PlaceError::Network(format!("{}: {e}", tmp.display())))?;
        std::fs::rename(&tmp, &ckpt).map_err(|e| io(&ckpt, e))?;
        let state = State {
            step,
            wall_s: self.wall(),
        };
        let p = self.opts.out.join(format!("{}.state.json", self.name));
        let text = serde_json::to_string(&state).map_err(|e| PlaceError::Network(e.to_string()))?;
        std::fs::write(&p, text).map_err(|e| io(&p, e))?;
        Ok(())
    }

    fn log(&mut self, p: &Progress) -> Result<(), PlaceError> {
        let line = serde_json::to_string(p).map_err(|e| PlaceError::Network(e.to_string()))?;
        writeln!(self.log, "{line}").map_err(|e| io(&self.opts.out, e))
    }
}

fn due(every: usize, step: usize, steps: usize) -> bool {
    step == steps || (every > 0 && step.is_multiple_of(every))
}

/// Trains `teachers` (created by the caller, e.g. [`TeacherSet::new`]) for `opts.steps` steps and
/// writes `teachers.safetensors` (prefixes `teacher0`, ...).
///
/// # Errors
/// [`PlaceError`] on data, tensor or file failure.
pub fn train_teachers(
    teachers: &mut TeacherSet,
    cfg: &VprNetConfig,
    source: &mut dyn PlaceSource,
    opts: &RunOptions,
    eval: Option<EvalFn<'_>>,
    progress: &mut dyn FnMut(&Progress),
) -> Result<RunSummary, PlaceError> {
    let name = "teachers";
    if let Some(init) = &opts.init {
        teachers.init_from(init)?;
    }
    let mut run = Run::open(name, opts, &mut teachers.varmap)?;
    let p = &opts.params;
    let mut opt = optimizer(&teachers.varmap, p)?;
    let mut sampler = rng(p.seed ^ 0x7EAC ^ run.state.step as u64);
    let mut last = StepLosses::default();
    let mut evals = Vec::new();
    for step in run.state.step..opts.steps {
        let lr = learning_rate(p, step, opts.steps);
        opt.set_learning_rate(lr);
        let batch = source.batch(p.batch, &mut sampler)?;
        last = teacher_step(teachers, &mut opt, &batch, p)?;
        let done = step + 1;
        evals.clear();
        if let Some(f) = eval
            && due(opts.eval_every, done, opts.steps)
        {
            for (i, t) in teachers.nets.iter().enumerate() {
                let d = LearnedDescriber::new(t.clone(), format!("teacher{i}"));
                evals.push((format!("teacher{i}"), f(&d)?));
            }
        }
        let pr = Progress {
            run: name.into(),
            step: done,
            steps: opts.steps,
            losses: last.clone(),
            lr,
            wall_s: run.wall(),
            eval: evals.clone(),
        };
        run.log(&pr)?;
        progress(&pr);
        if due(opts.checkpoint_every, done, opts.steps) {
            run.checkpoint(&teachers.varmap, done)?;
        }
    }
    let names: Vec<String> = (0..teachers.nets.len())
        .map(|i| format!("teacher{i}"))
        .collect();
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let weights = opts.out.join("teachers.safetensors");
    save_weights(&teachers.varmap, &refs, cfg, &weights)?;
    Ok(RunSummary {
        run: name.into(),
        steps: opts.steps,
        wall_s: run.wall(),
        final_losses: last,
        eval: evals,
        weights,
        params: p.clone(),
    })
}

/// Trains a student against frozen `teachers` (the first `teachers.len()` are used; none for
/// [`KdMode::None`]) and writes `<name>.safetensors` (prefix `student`).
///
/// # Errors
/// [`PlaceError`] on data, tensor or file failure.
#[allow(clippy::too_many_arguments)]
pub fn train_student(
    name: &str,
    cfg: &VprNetConfig,
    teacher_cfg: &VprNetConfig,
    teachers: &[VprNet],
    mode: KdMode,
    source: &mut dyn PlaceSource,
    opts: &RunOptions,
    eval: Option<EvalFn<'_>>,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(RunSummary, StudentTrainer), PlaceError> {
    let p = &opts.params;
    let n_teachers = if mode == KdMode::None {
        0
    } else {
        teachers.len()
    };
    let mut st = StudentTrainer::new(cfg, teacher_cfg, n_teachers.max(1), mode, p.seed)?;
    if let Some(init) = &opts.init {
        st.init_from(init)?;
    }
    let mut run = Run::open(name, opts, &mut st.varmap)?;
    let mut opt = optimizer(&st.varmap, p)?;
    let q_step = quantizer_step(p.hwgq_bits);
    let mut sampler = rng(p.seed ^ 0x57D ^ run.state.step as u64);
    let mut last = StepLosses::default();
    let mut evals = Vec::new();
    let used: &[VprNet] = if mode == KdMode::None { &[] } else { teachers };
    for step in run.state.step..opts.steps {
        let lr = learning_rate(p, step, opts.steps);
        opt.set_learning_rate(lr);
        let batch = source.batch(p.batch, &mut sampler)?;
        last = st.step(used, q_step, &mut opt, &batch, p)?;
        let done = step + 1;
        evals.clear();
        if let Some(f) = eval
            && due(opts.eval_every, done, opts.steps)
        {
            let d = LearnedDescriber::new(st.net.clone(), name.to_string());
            evals.push((name.to_string(), f(&d)?));
        }
        let pr = Progress {
            run: name.into(),
            step: done,
            steps: opts.steps,
            losses: last.clone(),
            lr,
            wall_s: run.wall(),
            eval: evals.clone(),
        };
        run.log(&pr)?;
        progress(&pr);
        if due(opts.checkpoint_every, done, opts.steps) {
            run.checkpoint(&st.varmap, done)?;
        }
    }
    let weights = opts.out.join(format!("{name}.safetensors"));
    save_weights(&st.varmap, &["student"], cfg, &weights)?;
    Ok((
        RunSummary {
            run: name.into(),
            steps: opts.steps,
            wall_s: run.wall(),
            final_losses: last,
            eval: evals,
            weights,
            params: p.clone(),
        },
        st,
    ))
}
