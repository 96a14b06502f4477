//! Trajectory and place-recognition evaluation that agrees with the tools the field trusts: evo
//! (APE, RPE), the KITTI odometry devkit (segment drift) and the TartanAir evaluator.
//!
//! Layer 1: depends only on [`flowloop_geometry`] and [`flowloop_io::formats`].
//!
//! # Pipeline
//! 1. Read both files ([`read_poses`], any [`PoseFormat`]; [`detect_format`] guesses). The ground
//!    truth is evo's *reference*, the estimate is aligned to it.
//! 2. Pair the poses ([`pair_up`]): by timestamp with evo's nearest-time association (maximum
//!    difference 0.01 s, offset 0, starting from the trajectory with fewer poses) when both files
//!    have stamps, by index otherwise (then the lengths must agree).
//! 3. Align the estimate ([`align()`], [`Alignment`]): none, origin, SE(3) or Sim(3) Umeyama on the
//!    positions, or scale only — exactly as `evo_ape`/`evo_rpe` `--align_origin`, `-a`, `-as`, `-s`.
//! 4. Compute the metric ([`Metric`]): APE translation part, RPE (delta in frames or metres, pairs
//!    chosen along the aligned estimate as evo does by default, or along the reference), KITTI
//!    segment drift, or the TartanAir evaluator convention (which aligns and scales in its own
//!    way, see [`tartan`]).
//! 5. Report ([`report`]): a text table or JSON, and a PNG or SVG plot (`plot`, feature `plot`).
//!
//! Every formula is in the docs of the submodule that implements it: [`io`], [`align`](mod@align),
//! [`metrics`], [`tartan`], [`place`], [`loops`].
//!
//! # Features
//! - `plot` (default): the `plot` module, on plotters (bitmap and SVG backends, an embedded
//!   DejaVu Sans subset for PNG text). `flowloop` turns it off unless its own `plot` feature is on.

pub mod align;
pub mod io;
pub mod loops;
pub mod metrics;
pub mod place;
#[cfg(feature = "plot")]
pub mod plot;
pub mod report;
pub mod tartan;

pub use self::align::{Alignment, AlignmentTransform, align};
pub use self::io::{Association, PoseSeries, associate, detect_format, pair_up, read_poses};
pub use self::loops::{LoopCriteria, LoopEvaluation, RunningLoopEvaluation, evaluate_loops};
pub use self::metrics::{
    DeltaUnit, ErrorSeries, KITTI_LENGTHS, KITTI_STEP, KittiDrift, LengthDrift, RpeOptions,
    RpeRelation, Segment, Stats, ape_translation, kitti_drift, rpe, rpe_pairs, segment_errors,
};
pub use self::place::{
    MatchOracle, PrCurve, PrPoint, Subset, ToleranceWindow, pr_curve, recall_at_n,
};
pub use self::tartan::{TARTAN_LENGTHS, TartanOptions, TartanScore, tartanair};
pub use flowloop_geometry::{Umeyama, UmeyamaError, umeyama};
pub use flowloop_io::formats::PoseFormat;

use flowloop_geometry::Trajectory;
use flowloop_io::formats::FormatError;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors of the evaluation module.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A pose file is malformed or cannot be read (names the file and line).
    #[error(transparent)]
    Format(#[from] FormatError),
    /// No timestamps of the two trajectories match.
    #[error(
        "no timestamps of {reference} and {estimate} match within {max_diff} s (offset {offset} s)"
    )]
    NoMatches {
        /// The reference (file name or "reference").
        reference: String,
        /// The estimate (file name or "estimate").
        estimate: String,
        /// The maximum difference used.
        max_diff: f64,
        /// The offset used.
        offset: f64,
    },
    /// Trajectories that must be paired are not (in-memory input without a file to point at).
    #[error("{0}")]
    Mismatch(String),
    /// The RPE delta selects no pose pair.
    #[error("delta {delta} {unit} produced no pose pairs among {poses} poses; try a smaller delta")]
    NoPairs {
        /// The delta.
        delta: f64,
        /// Its unit.
        unit: &'static str,
        /// Number of poses searched.
        poses: usize,
    },
    /// Too few or degenerate data for the requested computation.
    #[error("{0}")]
    Degenerate(String),
    /// An option value is invalid.
    #[error("invalid option: {0}")]
    InvalidOption(String),
    /// The plot could not be written.
    #[error("{path}: cannot write plot: {message}")]
    Plot {
        /// The output file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
}

impl From<UmeyamaError> for EvalError {
    fn from(e: UmeyamaError) -> Self {
        Self::Degenerate(e.0)
    }
}

/// Which metric to compute.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Metric {
    /// Absolute pose error, translation part.
    #[default]
    Ape,
    /// Relative pose error.
    Rpe,
    /// KITTI segment drift (100–800 m, every 10 frames).
    Kitti,
    /// The TartanAir evaluator convention.
    TartanAir,
}

impl Metric {
    /// The lowercase name (`ape`, `rpe`, `kitti`, `tartanair`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Ape => "ape",
            Self::Rpe => "rpe",
            Self::Kitti => "kitti",
            Self::TartanAir => "tartanair",
        }
    }
}

impl std::str::FromStr for Metric {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "ape" | "ate" => Ok(Self::Ape),
            "rpe" => Ok(Self::Rpe),
            "kitti" => Ok(Self::Kitti),
            "tartanair" | "tartan" => Ok(Self::TartanAir),
            other => Err(format!(
                "unknown metric '{other}' (ape, rpe, kitti, tartanair)"
            )),
        }
    }
}

/// Everything [`evaluate`] needs besides the two trajectories.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// The metric.
    pub metric: Metric,
    /// The alignment of the estimate (for the TartanAir metric only whether it corrects scale
    /// matters: Sim(3) or scale-only selects the evaluator's monocular `scale = True`).
    pub alignment: Alignment,
    /// RPE options.
    pub rpe: RpeOptions,
    /// Timestamp association.
    pub association: Association,
    /// KITTI segment lengths (metres).
    pub kitti_lengths: Vec<f64>,
    /// KITTI step between first frames.
    pub kitti_step: usize,
    /// TartanAir evaluator options (`scale` is taken from `alignment`).
    pub tartan: TartanOptions,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            metric: Metric::Ape,
            alignment: Alignment::None,
            rpe: RpeOptions::default(),
            association: Association::default(),
            kitti_lengths: KITTI_LENGTHS.to_vec(),
            kitti_step: KITTI_STEP,
            tartan: TartanOptions::default(),
        }
    }
}

/// The numbers of one metric.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum MetricResult {
    /// APE or RPE errors.
    Errors(ErrorSeries),
    /// KITTI segment drift.
    Drift(KittiDrift),
    /// TartanAir evaluator scores.
    Tartan(TartanScore),
}

/// The outcome of [`evaluate`]: the paired trajectories (estimate aligned), the alignment and the
/// metric's numbers.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    /// The configuration used.
    pub config: EvalConfig,
    /// The paired reference.
    pub reference: PoseSeries,
    /// The paired estimate, after alignment.
    pub estimate: PoseSeries,
    /// The transform applied to the estimate.
    pub alignment: AlignmentTransform,
    /// The numbers.
    pub result: MetricResult,
}

/// Pairs, aligns and evaluates `estimate` against `reference` (see the [module docs](self)).
///
/// # Errors
/// Any [`EvalError`] of the steps.
pub fn evaluate(
    reference: &PoseSeries,
    estimate: &PoseSeries,
    config: &EvalConfig,
) -> Result<Evaluation, EvalError> {
    let (reference, mut estimate) = pair_up(reference, estimate, &config.association)?;
    let raw_estimate = estimate.clone();
    let alignment = align(&reference, &mut estimate, config.alignment)?;
    let result = match config.metric {
        Metric::Ape => MetricResult::Errors(ape_translation(&reference, &estimate)?),
        Metric::Rpe => MetricResult::Errors(rpe(&reference, &estimate, &config.rpe)?),
        Metric::Kitti => MetricResult::Drift(kitti_drift(
            &reference,
            &estimate,
            &config.kitti_lengths,
            config.kitti_step,
        )?),
        Metric::TartanAir => {
            let opts = TartanOptions {
                scale: config.alignment.corrects_scale(),
                ..config.tartan
            };
            MetricResult::Tartan(tartanair(&reference, &raw_estimate, &opts)?)
        }
    };
    Ok(Evaluation {
        config: config.clone(),
        reference,
        estimate,
        alignment,
        result,
    })
}

/// Evaluates two in-memory trajectories of the same frames, paired by index (as the pipeline
/// produces them: one pose per frame, with ground truth from the same frames).
///
/// # Errors
/// Any [`EvalError`] of the steps.
pub fn evaluate_trajectories(
    reference: &Trajectory,
    estimate: &Trajectory,
    config: &EvalConfig,
) -> Result<Evaluation, EvalError> {
    evaluate(
        &PoseSeries::from_trajectory(reference, false),
        &PoseSeries::from_trajectory(estimate, false),
        config,
    )
}

/// Reads both files and runs [`evaluate`]; `None` formats are guessed with [`detect_format`].
///
/// # Errors
/// Any [`EvalError`], naming the file and line for bad input.
pub fn evaluate_files(
    reference: &Path,
    reference_format: Option<PoseFormat>,
    estimate: &Path,
    estimate_format: Option<PoseFormat>,
    config: &EvalConfig,
) -> Result<Evaluation, EvalError> {
    let rf = match reference_format {
        Some(f) => f,
        None => detect_format(reference)?,
    };
    let ef = match estimate_format {
        Some(f) => f,
        None => detect_format(estimate)?,
    };
    let r = read_poses(reference, rf)?;
    let e = read_poses(estimate, ef)?;
    evaluate(&r, &e, config)
}
