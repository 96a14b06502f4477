//! The multi-robot continual-learning experiment of paper C section 5.1.
//!
//! # Protocol
//!
//! For scenario `j = 0..scenarios`, robot `i = 0..=teachers` (0 = the student, `i >= 1` the
//! teachers in encounter order) is trained on `K` random place classes of training session
//! `(stride * i + j) mod S` (paper: stride 6, `S = 25`), choosing only among classes with at least
//! `min_class_frames` frames there. Each robot keeps nothing of its training data except, per
//! class, up to `replay_budget` samples for Replay and Prior and the first `R` of them for Mixup.
//!
//! Stage 0 is the student's supervised model. At stage `t >= 1` the student meets teacher `t`:
//! the teacher's known classes are reconstructed from the teacher (`N` per class, through a
//! [`QueryLog`], whose kept samples are the knowledge-transfer cost) and the classes only the
//! student knows are reconstructed from the student's current model with the same strategy
//! (section 5.1 item 5); a fresh classifier is distilled from the union. With Replay and Mixup
//! the replayed real samples received become part of the student's memory.
//!
//! # Metrics
//!
//! * top-1 accuracy over *all* frames of the test session after every stage (it includes classes
//!   no robot knows, as in the paper, so the ceiling is below 1);
//! * forgetting: top-1 on the test frames of the student's *original* classes at stage 0 minus at
//!   the last stage (positive = forgotten);
//! * references per scenario: the share of test frames in classes some robot knows (the ceiling
//!   of any student) and the top-1 of one classifier trained on the union of all robots' training
//!   data (the joint, data-sharing reference; its seed purpose is separate, so it changes no
//!   other number);
//! * transfer cost: pseudo samples sent by the teachers, and queries they answered;
//! * timings: seconds per supervised and per distillation training, milliseconds per pseudo sample
//!   reconstructed from a teacher.
//!
//! Every random choice comes from a ChaCha8 stream seeded by `(seed, purpose, scenario,
//! strategy, N, stage)`, so results do not depend on which strategies or sample counts run
//! together.

use super::mlp::{MlpConfig, PlaceMlp, TrainReport};
use super::sessions::{LabelledSet, PlaceDataset};
use super::{
    Access, Batch, BlackBox, ContinualError, Memory, PseudoSet, QueryLog, SamplerConfig, Strategy,
    reconstruct,
};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::Instant;

/// Parameters of [`run_experiment`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExperimentConfig {
    /// Strategies to compare.
    pub strategies: Vec<Strategy>,
    /// Student-teacher scenarios `j` (paper: 6).
    pub scenarios: usize,
    /// Teachers met in sequence (paper: 3).
    pub teachers: usize,
    /// Place classes `K` per robot (paper: 10).
    pub classes: usize,
    /// Pseudo samples per class `N` to sweep (the knowledge-transfer cost axis).
    pub samples: Vec<usize>,
    /// Master seed.
    pub seed: u64,
    /// Session index stride between robots of one scenario (paper: 6).
    pub session_stride: usize,
    /// A class is eligible for a robot only with at least this many frames in its session.
    pub min_class_frames: usize,
    /// Retained samples per class for Replay and Prior; `None` = the largest `N`.
    pub replay_budget: Option<usize>,
    /// Classifier training.
    pub mlp: MlpConfig,
    /// Sampling strategies.
    pub sampler: SamplerConfig,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        Self {
            strategies: Strategy::ALL.to_vec(),
            scenarios: 6,
            teachers: 3,
            classes: 10,
            samples: vec![1, 2, 5, 10, 20],
            seed: 0,
            session_stride: 6,
            min_class_frames: 4,
            replay_budget: None,
            mlp: MlpConfig::default(),
            sampler: SamplerConfig::default(),
        }
    }
}

/// Results of one strategy, averaged over scenarios. Maps are keyed by `N`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StrategyResult {
    /// Mean top-1 after stage 0, 1, ..., teachers.
    pub top1_by_stage: BTreeMap<usize, Vec<f64>>,
    /// Mean top-1 after the last stage.
    pub top1_by_samples: BTreeMap<usize, f64>,
    /// Standard deviation over scenarios of the last-stage top-1.
    pub top1_std: BTreeMap<usize, f64>,
    /// Mean of (top-1 on the student's original classes at stage 0 − at the last stage).
    pub forgetting: BTreeMap<usize, f64>,
    /// Mean top-1 on the student's original classes after every stage.
    pub original_by_stage: BTreeMap<usize, Vec<f64>>,
    /// Mean pseudo samples sent by all teachers of a scenario (the knowledge-transfer cost).
    pub transfer_cost: BTreeMap<usize, f64>,
    /// Mean queries answered by all teachers of a scenario.
    pub queries: BTreeMap<usize, f64>,
}

/// One scenario's robots.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScenarioInfo {
    /// Scenario index `j`.
    pub index: usize,
    /// Training-session index of robot 0 (student), 1, 2, ...
    pub sessions: Vec<usize>,
    /// Session names.
    pub session_names: Vec<String>,
    /// Known classes of each robot.
    pub classes: Vec<Vec<usize>>,
    /// Training frames of each robot.
    pub train_frames: Vec<usize>,
    /// Each robot's top-1 on the test frames of its own classes (`None` if the test session never
    /// visits them).
    pub own_class_top1: Vec<Option<f64>>,
    /// Each robot's top-1 on the whole test session.
    pub top1: Vec<f64>,
    /// Top-1 on the test session of one classifier trained (supervised, same MLP settings) on
    /// the union of all robots' training data: the joint, data-sharing reference. It is not an
    /// upper bound of the distilled students, which learn from soft answers to many more inputs.
    pub joint_top1: f64,
    /// Fraction of test frames whose class some robot of the scenario knows: the ceiling of any
    /// student's top-1 in this scenario.
    pub known_fraction: f64,
}

/// Reference accuracies, averaged over scenarios.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Reference {
    /// Mean top-1 of the student before any teacher (stage 0).
    pub student_top1: f64,
    /// Mean [`ScenarioInfo::joint_top1`].
    pub joint_top1: f64,
    /// Mean [`ScenarioInfo::known_fraction`].
    pub known_fraction: f64,
}

/// Timings of the run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Supervised trainings run.
    pub supervised_trainings: usize,
    /// Mean seconds per supervised training.
    pub supervised_train_s: f64,
    /// Distillation trainings run.
    pub distill_trainings: usize,
    /// Mean seconds per distillation training.
    pub distill_train_s: f64,
    /// Mean milliseconds per pseudo sample reconstructed from a teacher (sample generation,
    /// queries and selection), per strategy.
    pub ms_per_pseudo_sample: BTreeMap<String, f64>,
    /// Mean microseconds per query answered by a teacher (all strategies).
    pub us_per_query: f64,
    /// Wall time of the whole experiment, seconds.
    pub total_s: f64,
}

/// Everything [`run_experiment`] measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExperimentResult {
    /// The configuration run.
    pub config: ExperimentConfig,
    /// Place classes `|C|`.
    pub num_classes: usize,
    /// Frames in the test session.
    pub test_frames: usize,
    /// Per strategy (keyed by [`Strategy::name`]).
    pub strategies: BTreeMap<String, StrategyResult>,
    /// Per scenario.
    pub scenarios: Vec<ScenarioInfo>,
    /// Reference accuracies (stage 0, joint training, ceiling).
    pub reference: Reference,
    /// Timings.
    pub timing: Timing,
}

/// SplitMix64 of a tuple: independent seeds per purpose.
fn derive_seed(seed: u64, parts: &[u64]) -> u64 {
    let mut z = seed ^ 0x9e37_79b9_7f4a_7c15;
    for &p in parts {
        z = z.wrapping_add(p.wrapping_mul(0xbf58_476d_1ce4_e5b9) ^ 0x94d0_49bb_1331_11eb);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
    }
    z
}

/// A robot as the experiment holds it: model, known classes and what it retained.
struct Robot {
    model: Arc<PlaceMlp>,
    classes: BTreeSet<usize>,
    /// Retained real samples (up to the replay budget per class).
    retained: Memory,
}

fn memory_for(strategy: Strategy, retained: &Memory, cfg: &SamplerConfig) -> Memory {
    match strategy {
        Strategy::Replay => retained.clone(),
        Strategy::Mixup => retained.truncated(cfg.mixup_replay),
        _ => Memory::new(retained.dim()),
    }
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn std_dev(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
}

fn top1_on(
    model: &PlaceMlp,
    set: &LabelledSet,
    classes: &[usize],
) -> Result<Option<f64>, ContinualError> {
    let (x, y) = set.restricted(classes);
    if x.is_empty() {
        return Ok(None);
    }
    Ok(Some(model.top1(&x, &y)?))
}

#[derive(Default)]
struct TimingAcc {
    sup: Vec<f64>,
    distill: Vec<f64>,
    recon_s: BTreeMap<String, (f64, usize)>,
    query_s: f64,
    queries: usize,
}

/// Runs the experiment on `data`; `progress` receives one line per finished unit of work.
///
/// # Errors
/// [`ContinualError::InvalidConfig`] for empty strategy or sample lists, a zero `N`, `K` or
/// teacher count; [`ContinualError::Data`] if there are no training sessions or a robot's session
/// has no eligible class; training errors.
pub fn run_experiment(
    data: &PlaceDataset,
    cfg: &ExperimentConfig,
    progress: &mut dyn FnMut(&str),
) -> Result<ExperimentResult, ContinualError> {
    let start = Instant::now();
    if cfg.strategies.is_empty() || cfg.samples.is_empty() {
        return Err(ContinualError::InvalidConfig(
            "need at least one strategy and one sample count".into(),
        ));
    }
    if cfg.samples.contains(&0) || cfg.classes == 0 || cfg.teachers == 0 || cfg.scenarios == 0 {
        return Err(ContinualError::InvalidConfig(format!(
            "samples {:?}, classes {}, teachers {} and scenarios {} must all be positive",
            cfg.samples, cfg.classes, cfg.teachers, cfg.scenarios
        )));
    }
    let n_train = data.train.len();
    if n_train == 0 {
        return Err(ContinualError::Data("no training sessions".into()));
    }
    let num_classes = data.num_classes();
    let dim = data.input_dim();
    let max_n = cfg.samples.iter().copied().max().unwrap_or(1);
    let budget = cfg.replay_budget.unwrap_or(max_n).max(1);
    let mut samples = cfg.samples.clone();
    samples.sort_unstable();
    samples.dedup();

    // Per (strategy, N): per-scenario stage accuracies, original-class accuracies, costs.
    type Runs = BTreeMap<(usize, usize), Vec<(Vec<f64>, Option<Vec<f64>>, usize, usize)>>;
    let mut runs: Runs = BTreeMap::new();
    let mut scenarios = Vec::new();
    let mut tacc = TimingAcc::default();

    for j in 0..cfg.scenarios {
        // Robots of this scenario.
        let mut robots = Vec::new();
        let mut info = ScenarioInfo {
            index: j,
            sessions: Vec::new(),
            session_names: Vec::new(),
            classes: Vec::new(),
            train_frames: Vec::new(),
            own_class_top1: Vec::new(),
            top1: Vec::new(),
            joint_top1: f64::NAN,
            known_fraction: f64::NAN,
        };
        let mut joint_x = Batch::empty(dim);
        let mut joint_y: Vec<usize> = Vec::new();
        for i in 0..=cfg.teachers {
            let s = (cfg.session_stride * i + j) % n_train;
            let session = &data.train[s];
            let counts = session.class_counts(num_classes);
            let mut eligible: Vec<usize> = (0..num_classes)
                .filter(|&c| counts[c] >= cfg.min_class_frames.max(1))
                .collect();
            if eligible.is_empty() {
                return Err(ContinualError::Data(format!(
                    "session {} has no class with {} frames",
                    session.name, cfg.min_class_frames
                )));
            }
            let mut rng =
                ChaCha8Rng::seed_from_u64(derive_seed(cfg.seed, &[1, j as u64, i as u64]));
            eligible.shuffle(&mut rng);
            eligible.truncate(cfg.classes);
            eligible.sort_unstable();
            let (x, y) = session.restricted(&eligible);
            let (model, rep): (PlaceMlp, TrainReport) = PlaceMlp::train_supervised(
                &x,
                &y,
                num_classes,
                &cfg.mlp,
                derive_seed(cfg.seed, &[2, j as u64, i as u64]),
            )?;
            tacc.sup.push(rep.seconds);
            joint_x.extend(&x)?;
            joint_y.extend_from_slice(&y);
            let retained = Memory::retain(&x, &y, budget, &mut rng)?;
            info.sessions.push(s);
            info.session_names.push(session.name.clone());
            info.train_frames.push(x.rows());
            info.own_class_top1
                .push(top1_on(&model, &data.test, &eligible)?);
            info.top1
                .push(model.top1(&data.test.inputs, &data.test.labels)?);
            info.classes.push(eligible.clone());
            progress(&format!(
                "scenario {j} robot {i}: session {} ({}), classes {:?}, {} frames, trained in {:.2} s, test top-1 {:.3}",
                session.name,
                session.condition,
                eligible,
                x.rows(),
                rep.seconds,
                info.top1[i]
            ));
            robots.push(Robot {
                model: Arc::new(model),
                classes: eligible.into_iter().collect(),
                retained,
            });
        }
        let (joint, _) = PlaceMlp::train_supervised(
            &joint_x,
            &joint_y,
            num_classes,
            &cfg.mlp,
            derive_seed(cfg.seed, &[5, j as u64]),
        )?;
        info.joint_top1 = joint.top1(&data.test.inputs, &data.test.labels)?;
        let known: BTreeSet<usize> = robots
            .iter()
            .flat_map(|r| r.classes.iter().copied())
            .collect();
        info.known_fraction = data
            .test
            .labels
            .iter()
            .filter(|c| known.contains(c))
            .count() as f64
            / data.test.labels.len().max(1) as f64;
        progress(&format!(
            "scenario {j}: joint training on all robots' data: test top-1 {:.3}; {:.3} of the test frames are in known classes",
            info.joint_top1, info.known_fraction
        ));
        let student0 = &robots[0];
        let original: Vec<usize> = student0.classes.iter().copied().collect();
        let acc0 = info.top1[0];
        let orig0 = info.own_class_top1[0];

        for (si, &strategy) in cfg.strategies.iter().enumerate() {
            for &n in &samples {
                let mut model = Arc::clone(&student0.model);
                let mut classes = student0.classes.clone();
                let mut memory = memory_for(strategy, &student0.retained, &cfg.sampler);
                let pool = student0.retained.all();
                let mut accs = vec![acc0];
                let mut origs = orig0.map(|v| vec![v]);
                let mut sent = 0;
                let mut asked = 0;
                for (t, teacher) in robots.iter().enumerate().skip(1) {
                    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(
                        cfg.seed,
                        &[3, j as u64, si as u64, n as u64, t as u64],
                    ));
                    let teacher_memory = memory_for(strategy, &teacher.retained, &cfg.sampler);
                    let log = QueryLog::new(teacher.model.as_ref());
                    let teacher_classes: Vec<usize> = teacher.classes.iter().copied().collect();
                    let t0 = Instant::now();
                    let from_teacher = reconstruct(
                        strategy,
                        &log,
                        &teacher_classes,
                        n,
                        Access {
                            memory: Some(&teacher_memory),
                            prior_pool: Some(&pool),
                        },
                        &cfg.sampler,
                        dim,
                        num_classes,
                        &mut rng,
                    )?;
                    let dt = t0.elapsed().as_secs_f64();
                    log.record_transfer(from_teacher.len());
                    let e = tacc.recon_s.entry(strategy.name().to_string()).or_default();
                    e.0 += dt;
                    e.1 += from_teacher.len();
                    tacc.query_s += dt;
                    tacc.queries += log.queries();
                    sent += log.transferred();
                    asked += log.queries();

                    let student_only: Vec<usize> =
                        classes.difference(&teacher.classes).copied().collect();
                    let from_self = reconstruct(
                        strategy,
                        model.as_ref() as &dyn BlackBox,
                        &student_only,
                        n,
                        Access {
                            memory: Some(&memory),
                            prior_pool: Some(&pool),
                        },
                        &cfg.sampler,
                        dim,
                        num_classes,
                        &mut rng,
                    )?;
                    let mut union = PseudoSet::empty(dim, num_classes);
                    union.extend(&from_teacher)?;
                    union.extend(&from_self)?;
                    let (next, rep) = PlaceMlp::train_distill(
                        &union.inputs,
                        &union.targets,
                        &cfg.mlp,
                        derive_seed(cfg.seed, &[4, j as u64, si as u64, n as u64, t as u64]),
                    )?;
                    tacc.distill.push(rep.seconds);
                    for (k, &c) in from_teacher.classes.iter().enumerate() {
                        if from_teacher.replayed[k] {
                            memory.add(c, &from_teacher.inputs.select(&[k]))?;
                        }
                    }
                    classes.extend(teacher.classes.iter().copied());
                    model = Arc::new(next);
                    accs.push(model.top1(&data.test.inputs, &data.test.labels)?);
                    if let Some(o) = origs.as_mut() {
                        o.push(top1_on(&model, &data.test, &original)?.unwrap_or(f64::NAN));
                    }
                }
                progress(&format!(
                    "scenario {j} {strategy:>7} N={n:<3}: top-1 by stage {}; sent {sent}, queries {asked}",
                    accs.iter()
                        .map(|a| format!("{a:.3}"))
                        .collect::<Vec<_>>()
                        .join(" -> ")
                ));
                runs.entry((si, n))
                    .or_default()
                    .push((accs, origs, sent, asked));
            }
        }
        scenarios.push(info);
    }

    let mut strategies = BTreeMap::new();
    for (si, &strategy) in cfg.strategies.iter().enumerate() {
        let mut r = StrategyResult::default();
        for &n in &samples {
            let Some(rs) = runs.get(&(si, n)) else {
                continue;
            };
            let stages = cfg.teachers + 1;
            let by_stage: Vec<f64> = (0..stages)
                .map(|s| mean(&rs.iter().map(|x| x.0[s]).collect::<Vec<_>>()))
                .collect();
            let finals: Vec<f64> = rs.iter().map(|x| x.0[stages - 1]).collect();
            let with_orig: Vec<&Vec<f64>> = rs.iter().filter_map(|x| x.1.as_ref()).collect();
            let orig_by_stage: Vec<f64> = (0..stages)
                .map(|s| mean(&with_orig.iter().map(|o| o[s]).collect::<Vec<_>>()))
                .collect();
            let forgetting = mean(
                &with_orig
                    .iter()
                    .map(|o| o[0] - o[stages - 1])
                    .collect::<Vec<_>>(),
            );
            r.top1_by_samples.insert(n, mean(&finals));
            r.top1_std.insert(n, std_dev(&finals));
            r.top1_by_stage.insert(n, by_stage);
            r.original_by_stage.insert(n, orig_by_stage);
            r.forgetting.insert(n, forgetting);
            r.transfer_cost
                .insert(n, mean(&rs.iter().map(|x| x.2 as f64).collect::<Vec<_>>()));
            r.queries
                .insert(n, mean(&rs.iter().map(|x| x.3 as f64).collect::<Vec<_>>()));
        }
        strategies.insert(strategy.name().to_string(), r);
    }
    let timing = Timing {
        supervised_trainings: tacc.sup.len(),
        supervised_train_s: mean(&tacc.sup),
        distill_trainings: tacc.distill.len(),
        distill_train_s: mean(&tacc.distill),
        ms_per_pseudo_sample: tacc
            .recon_s
            .iter()
            .map(|(k, &(s, n))| (k.clone(), 1e3 * s / n.max(1) as f64))
            .collect(),
        us_per_query: 1e6 * tacc.query_s / tacc.queries.max(1) as f64,
        total_s: start.elapsed().as_secs_f64(),
    };
    let reference = Reference {
        student_top1: mean(&scenarios.iter().map(|s| s.top1[0]).collect::<Vec<_>>()),
        joint_top1: mean(&scenarios.iter().map(|s| s.joint_top1).collect::<Vec<_>>()),
        known_fraction: mean(
            &scenarios
                .iter()
                .map(|s| s.known_fraction)
                .collect::<Vec<_>>(),
        ),
    };
    Ok(ExperimentResult {
        config: cfg.clone(),
        num_classes,
        test_frames: data.test.labels.len(),
        strategies,
        scenarios,
        reference,
        timing,
    })
}

/// Builds a labelled set from raw parts (tests and custom data).
///
/// # Errors
/// [`ContinualError::Shape`] if the label count differs from the rows.
pub fn labelled_set(
    name: &str,
    inputs: Batch,
    labels: Vec<usize>,
) -> Result<LabelledSet, ContinualError> {
    if inputs.rows() != labels.len() {
        return Err(ContinualError::Shape(format!(
            "{} inputs with {} labels",
            inputs.rows(),
            labels.len()
        )));
    }
    Ok(LabelledSet {
        name: name.to_string(),
        condition: String::new(),
        inputs,
        labels,
    })
}
