//! Pipeline configuration (serde; read from TOML with [`super::SlamBuilder::from_toml`]).

use crate::odometry::GeometricConfig;
use crate::place_recognition::LoopCloserParams;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The configuration file cannot be read.
    #[error("{path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The TOML is malformed, a value has the wrong type, or a key is unknown (a typo would
    /// otherwise silently run the default); the parser's message names the key, line and column.
    #[error("{origin}: invalid configuration: {source}")]
    Toml {
        /// The file, or `<string>` for text passed directly.
        origin: String,
        /// The TOML parser's error.
        #[source]
        source: toml::de::Error,
    },
    /// The configuration asks for a backend this build does not include.
    #[error("{what} needs flowloop built with the `{feature}` feature")]
    MissingFeature {
        /// What was asked for.
        what: &'static str,
        /// The Cargo feature it needs.
        feature: &'static str,
    },
}

impl SlamConfig {
    /// Parses a TOML configuration; `origin` names it in errors (a file path, `<string>`).
    ///
    /// # Errors
    /// [`ConfigError::Toml`] naming `origin` and, through the parser's message, the unknown key
    /// or bad value with its line and column.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|source| ConfigError::Toml {
            origin: origin.to_string(),
            source,
        })
    }

    /// Reads a TOML configuration file.
    ///
    /// # Errors
    /// [`ConfigError::Read`] if it cannot be read, [`ConfigError::Toml`] naming the file (and
    /// the key, line and column) if it is not a valid configuration.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }
}

/// Which odometry backend runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OdometryKind {
    /// FAST + LK + 5-point essential (the classical baseline).
    #[default]
    Geometric,
    /// The learned triple head (needs the `learned` feature and weights).
    Learned,
}

impl std::str::FromStr for OdometryKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "geometric" => Ok(Self::Geometric),
            "learned" => Ok(Self::Learned),
            other => Err(format!("unknown odometry '{other}' (geometric, learned)")),
        }
    }
}

/// Which place descriptor proposes loop closures. All kinds share the descriptor database, the
/// gating and the ORB + 5-point + Sim(3) verification of
/// [`crate::place_recognition::DescriptorLoopCloser`]; they differ in the retrieval descriptor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LoopClosureKind {
    /// No loop closure: odometry only.
    None,
    /// The raw-thumbnail descriptor (no weights needed; the default without the `learned`
    /// feature).
    Raw,
    /// The distilled ASHT-KD student (paper B) of the shipped `weights/vpr/student.safetensors`
    /// (compiled in; needs the `learned` feature, and is the default with it).
    Student,
    /// The student fused with the raw thumbnail, equal weights
    /// ([`crate::place_recognition::FusedDescriber`]; needs the `learned` feature): on
    /// Nordland's held-out files it recalls more than either alone. Written `student+raw`.
    #[serde(rename = "student+raw")]
    StudentRaw,
    /// The triple head's MixVPR descriptor of the embedded `tiny` network (paper A; needs the
    /// `learned` feature). It runs its own backbone pass on each keyframe.
    Triple,
}

impl Default for LoopClosureKind {
    /// [`LoopClosureKind::Student`] with the `learned` feature, [`LoopClosureKind::Raw`]
    /// without.
    fn default() -> Self {
        if cfg!(feature = "learned") {
            Self::Student
        } else {
            Self::Raw
        }
    }
}

impl std::str::FromStr for LoopClosureKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Self::None),
            "raw" => Ok(Self::Raw),
            "student" => Ok(Self::Student),
            "student+raw" => Ok(Self::StudentRaw),
            "triple" => Ok(Self::Triple),
            other => Err(format!(
                "unknown loop closure '{other}' (none, raw, student, student+raw, triple)"
            )),
        }
    }
}

/// When a frame becomes a keyframe.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KeyframePolicy {
    /// Median feature displacement accumulated since the last keyframe, pixels.
    pub min_parallax_px: f64,
    /// Rotation since the last keyframe, degrees.
    pub max_rotation_deg: f64,
    /// Time since the last keyframe, seconds.
    pub max_interval_s: f64,
}

impl Default for KeyframePolicy {
    fn default() -> Self {
        Self {
            min_parallax_px: 20.0,
            max_rotation_deg: 5.0,
            max_interval_s: 1.0,
        }
    }
}

/// Configuration of a [`super::Slam`].
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlamConfig {
    /// Odometry backend.
    pub odometry: OdometryKind,
    /// Parameters of the geometric backend.
    pub geometric: GeometricConfig,
    /// Parameters of the learned backend (network input size, weights, pose source).
    #[cfg(feature = "learned")]
    pub learned: crate::odometry::LearnedConfig,
    /// Keyframe policy.
    pub keyframes: KeyframePolicy,
    /// Scale every odometry step by the ground-truth step length when frames carry ground truth
    /// (TartanVO's evaluation convention; for evaluating rotation and direction only).
    pub ground_truth_scale: bool,
    /// Loop-closure proposer used when none is passed to the builder.
    pub loop_closure: LoopClosureKind,
    /// Retrieval and verification parameters of the loop closer.
    pub loop_closer: LoopCloserParams,
    /// Where a keyframe's loop closing runs: `"background"` (the default: on a thread of its
    /// own beside the odometry, the same result) or `"caller"`.
    pub loop_closing_thread: super::LoopClosingThread,
    /// The information of the graph's odometry edges: `"fixed"` (the default: one constant,
    /// [`super::fixed_information`]) or `"propagated"` (from the odometry's estimates since the
    /// previous keyframe, softer where the odometry was weak; measured against `fixed` in
    /// [`super::OdometryEdgeInformation`]).
    pub odometry_edges: super::OdometryEdgeInformation,
}
