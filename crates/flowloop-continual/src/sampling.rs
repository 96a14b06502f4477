//! Pseudo-training-set reconstruction from a model: the membership-inference sampling strategies
//! of paper C section 4.2.
//!
//! A pseudo set is `{(x_i, P(y | x_i))}`: inputs chosen by a strategy and the model's answers as
//! soft targets. Inputs live in the embedding space of the place classifiers (here the sparse
//! reciprocal-rank feature of a class-probability map, see [`super::embedding`]). Counts are *per
//! class*, as in paper C section 5.1 item 4: reconstructing classes `C'` with `N` samples per
//! class yields (at most) `N |C'|` pseudo samples.
//!
//! # Strategies
//!
//! * **Uniform (US)**, eq. 4: `x = u / ||u||_1`, `u ~ U[0, 1)^d`.
//! * **Reciprocal rank (RR)**, eqs. 5-6: `x = f_RR(u / ||u||_1)`, where `f_RR` gives the `j`-th
//!   largest entry the value `1 / j`. Here the *sparse k-hot* RRF (section 5.1 item 7, `k = 10`):
//!   only the `k` largest entries are kept, the rest are 0 ([`reciprocal_rank`]).
//! * **Entropy**, eq. 7: draw `pool * N |C'|` RR candidates and keep, per class, the `N` with the
//!   lowest predictive entropy `H(x) = -sum_y P(y|x) ln P(y|x)` ([`lowest_entropy`]), on the
//!   hypothesis that confident answers come from near the training members.
//! * **Replay**: up to `N` of the model owner's *retained real* training samples per class, with
//!   the model's answers as targets (not black-box: it needs the owner's data).
//! * **Prior**: the *student's own* retained training samples used as queries (only the student
//!   cooperates).
//! * **Mixup**, eq. 8: `R` replayed samples per class plus `N - R` RR or Entropy samples.
//!
//! # Assigning generated samples to classes
//!
//! A generated candidate counts for class `c` when the model's most probable class is `c`. US and
//! RR keep the first `N` candidates of each class (drawing at most `candidate_factor * N |C'|`
//! candidates), Entropy the `N` lowest-entropy ones of its pool. A class whose bin stays short is
//! topped up with the unused candidates of highest `P(c | x)`, so every class gets exactly `N`
//! samples and the transfer cost is `N |C'|` for every strategy that generates its queries. Ties
//! are broken by candidate order, so a seeded generator gives a reproducible set.

use super::batch::argmax;
use super::{Batch, Memory};
use super::{BlackBox, ContinualError};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

/// Sparse k-hot reciprocal-rank feature (paper C eq. 6 with section 5.1 item 7).
///
/// Entry `i` is `1 / rank_i` if `x_i` is among the `k` largest entries (rank 1 = largest) and 0
/// otherwise. Equal values are ranked by index (the lower index ranks first); NaN ranks last.
/// `k >= x.len()` gives the dense RRF.
pub fn reciprocal_rank(x: &[f32], k: usize) -> Vec<f32> {
    let mut order: Vec<usize> = (0..x.len()).collect();
    order.sort_by(|&a, &b| {
        let (va, vb) = (x[a], x[b]);
        match (va.is_nan(), vb.is_nan()) {
            (true, true) => a.cmp(&b),
            (true, false) => std::cmp::Ordering::Greater,
            (false, true) => std::cmp::Ordering::Less,
            (false, false) => vb.total_cmp(&va).then(a.cmp(&b)),
        }
    });
    let mut out = vec![0.0; x.len()];
    for (rank0, &i) in order.iter().take(k).enumerate() {
        out[i] = 1.0 / (rank0 + 1) as f32;
    }
    out
}

/// A uniform sample `u / ||u||_1` with `u ~ U[0, 1)^dim` (paper C eq. 4).
pub fn uniform_l1<R: Rng + ?Sized>(dim: usize, rng: &mut R) -> Vec<f32> {
    loop {
        let u: Vec<f32> = (0..dim).map(|_| rng.random::<f32>()).collect();
        let s: f32 = u.iter().sum();
        if s > 0.0 || dim == 0 {
            return u
                .into_iter()
                .map(|v| v / s.max(f32::MIN_POSITIVE))
                .collect();
        }
    }
}

/// Shannon entropy `-sum p ln p` of a distribution, nats (`0 ln 0 = 0`; negative entries are
/// treated as 0).
pub fn entropy(p: &[f32]) -> f32 {
    p.iter()
        .filter(|&&v| v > 0.0)
        .map(|&v| -(f64::from(v) * f64::from(v).ln()))
        .sum::<f64>() as f32
}

/// Indices of the `n` rows of `probs` with the lowest [`entropy`], lowest first (ties by index).
pub fn lowest_entropy(probs: &Batch, n: usize) -> Vec<usize> {
    let h: Vec<f32> = probs.iter().map(entropy).collect();
    let mut idx: Vec<usize> = (0..h.len()).collect();
    idx.sort_by(|&a, &b| h[a].total_cmp(&h[b]).then(a.cmp(&b)));
    idx.truncate(n);
    idx
}

/// A pseudo-sample strategy of paper C section 4.2.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Strategy {
    /// Uniform sampling, L1-normalised (eq. 4).
    Uniform,
    /// Sparse k-hot reciprocal-rank features of uniform samples (eqs. 5-6).
    ReciprocalRank,
    /// The lowest-entropy RR samples of a larger pool (eq. 7).
    Entropy,
    /// The model owner's retained training samples (not black-box).
    Replay,
    /// The student's own retained training samples as queries.
    Prior,
    /// `R` replayed samples plus `N - R` generated ones (eq. 8).
    Mixup,
}

impl Strategy {
    /// All six strategies, in the order paper C reports them.
    pub const ALL: [Strategy; 6] = [
        Strategy::Uniform,
        Strategy::ReciprocalRank,
        Strategy::Entropy,
        Strategy::Replay,
        Strategy::Prior,
        Strategy::Mixup,
    ];

    /// Short name (`us`, `rr`, `entropy`, `replay`, `prior`, `mixup`).
    pub fn name(self) -> &'static str {
        match self {
            Strategy::Uniform => "us",
            Strategy::ReciprocalRank => "rr",
            Strategy::Entropy => "entropy",
            Strategy::Replay => "replay",
            Strategy::Prior => "prior",
            Strategy::Mixup => "mixup",
        }
    }

    /// `true` if the strategy needs nothing but queries to the model (US, RR, Entropy).
    pub fn is_black_box(self) -> bool {
        matches!(
            self,
            Strategy::Uniform | Strategy::ReciprocalRank | Strategy::Entropy
        )
    }

    /// Parses a comma-separated list of names, or `all`.
    ///
    /// # Errors
    /// [`ContinualError::InvalidConfig`] naming an unknown strategy.
    pub fn parse_list(s: &str) -> Result<Vec<Strategy>, ContinualError> {
        if s.trim() == "all" {
            return Ok(Self::ALL.to_vec());
        }
        let mut out = Vec::new();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let st: Strategy = part.parse()?;
            if !out.contains(&st) {
                out.push(st);
            }
        }
        if out.is_empty() {
            return Err(ContinualError::InvalidConfig(
                "no strategy given (use `all` or a list like `rr,entropy`)".into(),
            ));
        }
        Ok(out)
    }
}

impl fmt::Display for Strategy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Strategy {
    type Err = ContinualError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "us" | "uniform" => Strategy::Uniform,
            "rr" | "reciprocal-rank" | "reciprocal_rank" => Strategy::ReciprocalRank,
            "entropy" => Strategy::Entropy,
            "replay" => Strategy::Replay,
            "prior" => Strategy::Prior,
            "mixup" => Strategy::Mixup,
            other => {
                return Err(ContinualError::InvalidConfig(format!(
                    "unknown strategy `{other}` (us, rr, entropy, replay, prior, mixup, all)"
                )));
            }
        })
    }
}

/// Parameters of the sampling strategies.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplerConfig {
    /// `k` of the sparse k-hot RRF (paper: 10).
    pub k: usize,
    /// Entropy: RR candidates drawn per kept sample.
    pub entropy_pool: usize,
    /// US / RR: at most this many candidates are drawn per kept sample while filling the bins.
    pub candidate_factor: usize,
    /// Mixup: replayed samples per class `R` (paper: 1).
    pub mixup_replay: usize,
    /// Mixup: the generator of the other `N - R` samples (`ReciprocalRank` or `Entropy`).
    pub mixup_base: Strategy,
    /// Queries per call to the model.
    pub chunk: usize,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self {
            k: 10,
            entropy_pool: 10,
            candidate_factor: 20,
            mixup_replay: 1,
            mixup_base: Strategy::Entropy,
            chunk: 2048,
        }
    }
}

/// A reconstructed pseudo-training set `{(x_i, P(y | x_i))}`.
#[derive(Clone, Debug, PartialEq)]
pub struct PseudoSet {
    /// Inputs `x_i`.
    pub inputs: Batch,
    /// Soft targets `P(y | x_i)` answered by the model.
    pub targets: Batch,
    /// The class each sample was drawn for.
    pub classes: Vec<usize>,
    /// `true` where the input is a retained real sample (Replay, Mixup), `false` where it was
    /// generated or came from the Prior pool.
    pub replayed: Vec<bool>,
}

impl PseudoSet {
    /// An empty set for inputs of dimension `dim` and `num_classes` outputs.
    pub fn empty(dim: usize, num_classes: usize) -> Self {
        Self {
            inputs: Batch::empty(dim),
            targets: Batch::empty(num_classes),
            classes: Vec::new(),
            replayed: Vec::new(),
        }
    }

    /// Number of pseudo samples.
    pub fn len(&self) -> usize {
        self.classes.len()
    }

    /// `true` if there are no samples.
    pub fn is_empty(&self) -> bool {
        self.classes.is_empty()
    }

    /// Appends all samples of `other`.
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if the dimensions differ.
    pub fn extend(&mut self, other: &PseudoSet) -> Result<(), ContinualError> {
        self.inputs.extend(&other.inputs)?;
        self.targets.extend(&other.targets)?;
        self.classes.extend_from_slice(&other.classes);
        self.replayed.extend_from_slice(&other.replayed);
        Ok(())
    }
}

/// What a reconstruction may use besides queries to the model.
#[derive(Clone, Copy, Default)]
pub struct Access<'a> {
    /// The model owner's retained training samples (Replay, Mixup).
    pub memory: Option<&'a Memory>,
    /// The querying student's own retained samples (Prior).
    pub prior_pool: Option<&'a Batch>,
}

/// Reconstructs a pseudo set of `n` samples for each class in `classes` from `model`.
///
/// `dim` is the input dimension and `num_classes` the size of the model's output. Replay and
/// Mixup read `access.memory` (a class missing from it yields fewer replayed samples; Mixup fills
/// the gap with generated ones), Prior reads `access.prior_pool`.
///
/// # Errors
/// [`ContinualError::InvalidConfig`] if the strategy needs an access that is missing or
/// `mixup_base` is not RR or Entropy; errors of [`BlackBox::query`].
#[allow(clippy::too_many_arguments)]
pub fn reconstruct<R: Rng + ?Sized>(
    strategy: Strategy,
    model: &dyn BlackBox,
    classes: &[usize],
    n: usize,
    access: Access<'_>,
    cfg: &SamplerConfig,
    dim: usize,
    num_classes: usize,
    rng: &mut R,
) -> Result<PseudoSet, ContinualError> {
    let quotas: BTreeMap<usize, usize> = classes.iter().map(|&c| (c, n)).collect();
    match strategy {
        Strategy::Uniform => generated(
            model,
            &quotas,
            Gen::Uniform,
            Pick::First,
            cfg,
            dim,
            num_classes,
            rng,
        ),
        Strategy::ReciprocalRank => generated(
            model,
            &quotas,
            Gen::Rr,
            Pick::First,
            cfg,
            dim,
            num_classes,
            rng,
        ),
        Strategy::Entropy => generated(
            model,
            &quotas,
            Gen::Rr,
            Pick::LowestEntropy,
            cfg,
            dim,
            num_classes,
            rng,
        ),
        Strategy::Replay => {
            let memory = access.memory.ok_or_else(|| {
                ContinualError::InvalidConfig("replay needs the model owner's memory".into())
            })?;
            replay(model, memory, &quotas, dim, num_classes)
        }
        Strategy::Prior => {
            let pool = access.prior_pool.ok_or_else(|| {
                ContinualError::InvalidConfig("prior needs the student's retained samples".into())
            })?;
            prior(model, pool, &quotas, cfg, num_classes)
        }
        Strategy::Mixup => {
            let memory = access.memory.ok_or_else(|| {
                ContinualError::InvalidConfig("mixup needs the model owner's memory".into())
            })?;
            let r: BTreeMap<usize, usize> = quotas
                .iter()
                .map(|(&c, &q)| (c, q.min(cfg.mixup_replay)))
                .collect();
            let mut set = replay(model, memory, &r, dim, num_classes)?;
            let mut rest = quotas.clone();
            for &c in &set.classes {
                if let Some(q) = rest.get_mut(&c) {
                    *q = q.saturating_sub(1);
                }
            }
            let pick = match cfg.mixup_base {
                Strategy::ReciprocalRank => Pick::First,
                Strategy::Entropy => Pick::LowestEntropy,
                other => {
                    return Err(ContinualError::InvalidConfig(format!(
                        "mixup_base must be rr or entropy, not {other}"
                    )));
                }
            };
            let gen_set = generated(model, &rest, Gen::Rr, pick, cfg, dim, num_classes, rng)?;
            set.extend(&gen_set)?;
            Ok(set)
        }
    }
}

#[derive(Clone, Copy)]
enum Gen {
    Uniform,
    Rr,
}

#[derive(Clone, Copy, PartialEq)]
enum Pick {
    First,
    LowestEntropy,
}

fn check_answers(
    answers: &Batch,
    queries: usize,
    num_classes: usize,
) -> Result<(), ContinualError> {
    if answers.rows() != queries || (queries > 0 && answers.dim() != num_classes) {
        return Err(ContinualError::Shape(format!(
            "{queries} queries answered with {} rows of dimension {} (expected {num_classes})",
            answers.rows(),
            answers.dim()
        )));
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn generated<R: Rng + ?Sized>(
    model: &dyn BlackBox,
    quotas: &BTreeMap<usize, usize>,
    gen_kind: Gen,
    pick: Pick,
    cfg: &SamplerConfig,
    dim: usize,
    num_classes: usize,
    rng: &mut R,
) -> Result<PseudoSet, ContinualError> {
    let needed: usize = quotas.values().sum();
    if needed == 0 {
        return Ok(PseudoSet::empty(dim, num_classes));
    }
    let budget = match pick {
        Pick::First => cfg.candidate_factor.max(1) * needed,
        Pick::LowestEntropy => cfg.entropy_pool.max(1) * needed,
    };
    let mut cands = Batch::empty(dim);
    let mut probs = Batch::empty(num_classes);
    let mut bins: BTreeMap<usize, Vec<usize>> = quotas.keys().map(|&c| (c, Vec::new())).collect();
    while cands.rows() < budget {
        let m = cfg.chunk.max(1).min(budget - cands.rows());
        let mut chunk = Batch::empty(dim);
        for _ in 0..m {
            let u = uniform_l1(dim, rng);
            let x = match gen_kind {
                Gen::Uniform => u,
                Gen::Rr => reciprocal_rank(&u, cfg.k),
            };
            chunk.push(&x)?;
        }
        let p = model.query(&chunk)?;
        check_answers(&p, m, num_classes)?;
        let base = cands.rows();
        for (i, row) in p.iter().enumerate() {
            if let Some(bin) = bins.get_mut(&argmax(row)) {
                bin.push(base + i);
            }
        }
        cands.extend(&chunk)?;
        probs.extend(&p)?;
        if pick == Pick::First && bins.iter().all(|(c, b)| b.len() >= quotas[c]) {
            break;
        }
    }
    let entropies: Vec<f32> = probs.iter().map(entropy).collect();
    let mut chosen: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    let mut used = vec![false; cands.rows()];
    for (&c, bin) in &mut bins {
        if pick == Pick::LowestEntropy {
            bin.sort_by(|&a, &b| entropies[a].total_cmp(&entropies[b]).then(a.cmp(&b)));
        }
        bin.truncate(quotas[&c]);
        for &i in bin.iter() {
            used[i] = true;
        }
        chosen.insert(c, bin.clone());
    }
    top_up(&mut chosen, quotas, &probs, &mut used);
    Ok(assemble(&cands, &probs, &chosen))
}

/// Fills short classes with the unused rows of highest `P(c | x)` (ties by row order).
fn top_up(
    chosen: &mut BTreeMap<usize, Vec<usize>>,
    quotas: &BTreeMap<usize, usize>,
    probs: &Batch,
    used: &mut [bool],
) {
    for (&c, &q) in quotas {
        let have = chosen.get(&c).map_or(0, Vec::len);
        if have >= q || c >= probs.dim() {
            continue;
        }
        let mut free: Vec<usize> = (0..probs.rows()).filter(|&i| !used[i]).collect();
        free.sort_by(|&a, &b| probs.row(b)[c].total_cmp(&probs.row(a)[c]).then(a.cmp(&b)));
        free.truncate(q - have);
        for &i in &free {
            used[i] = true;
        }
        chosen.entry(c).or_default().extend(free);
    }
}

fn assemble(inputs: &Batch, probs: &Batch, chosen: &BTreeMap<usize, Vec<usize>>) -> PseudoSet {
    let mut idx = Vec::new();
    let mut classes = Vec::new();
    for (&c, rows) in chosen {
        idx.extend_from_slice(rows);
        classes.extend(std::iter::repeat_n(c, rows.len()));
    }
    PseudoSet {
        inputs: inputs.select(&idx),
        targets: probs.select(&idx),
        replayed: vec![false; classes.len()],
        classes,
    }
}

fn replay(
    model: &dyn BlackBox,
    memory: &Memory,
    quotas: &BTreeMap<usize, usize>,
    dim: usize,
    num_classes: usize,
) -> Result<PseudoSet, ContinualError> {
    let mut inputs = Batch::empty(dim);
    let mut classes = Vec::new();
    for (&c, &q) in quotas {
        if let Some(b) = memory.get(c) {
            for row in b.iter().take(q) {
                inputs.push(row)?;
                classes.push(c);
            }
        }
    }
    if inputs.is_empty() {
        return Ok(PseudoSet::empty(dim, num_classes));
    }
    let targets = model.query(&inputs)?;
    check_answers(&targets, inputs.rows(), num_classes)?;
    Ok(PseudoSet {
        inputs,
        targets,
        replayed: vec![true; classes.len()],
        classes,
    })
}

fn prior(
    model: &dyn BlackBox,
    pool: &Batch,
    quotas: &BTreeMap<usize, usize>,
    cfg: &SamplerConfig,
    num_classes: usize,
) -> Result<PseudoSet, ContinualError> {
    let mut probs = Batch::empty(num_classes);
    let mut start = 0;
    while start < pool.rows() {
        let end = (start + cfg.chunk.max(1)).min(pool.rows());
        let idx: Vec<usize> = (start..end).collect();
        let p = model.query(&pool.select(&idx))?;
        check_answers(&p, idx.len(), num_classes)?;
        probs.extend(&p)?;
        start = end;
    }
    let mut chosen: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    let mut used = vec![false; pool.rows()];
    for (i, row) in probs.iter().enumerate() {
        let c = argmax(row);
        if let Some(&q) = quotas.get(&c) {
            let bin = chosen.entry(c).or_default();
            if bin.len() < q {
                bin.push(i);
                used[i] = true;
            }
        }
    }
    top_up(&mut chosen, quotas, &probs, &mut used);
    Ok(assemble(pool, &probs, &chosen))
}
