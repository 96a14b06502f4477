//! Continual multi-robot place learning from black-box teachers (paper C, Tsukahara et al.).
//!
//! A travelling robot (the *student*) meets local robots (*teachers*) one after another. Each
//! robot owns a place classifier `M: x -> P(y | x)` over the same place classes `C` (a 10 x 10
//! grid over the bird's-eye workspace, [`GridPartition`]), trained on the `K` classes it saw. A
//! teacher is a [`BlackBox`]: it answers queries and nothing else. At each encounter the student
//! reconstructs pseudo training sets by membership-inference sampling ([`sampling`]) and
//! distils a new model from their union (paper C eq. 3):
//!
//! ```text
//! M_{i+1} = L~( I(M_i) ∪ I*(M_teacher) )
//! ```
//!
//! where `I*(M_teacher)` holds `N` samples per class for the classes the teacher knows (the only
//! knowledge transferred, counted as its cost) and `I(M_i)` holds `N` samples per class for the
//! classes only the student knows, reconstructed from the student itself with the same strategy.
//! Training data are discarded after training, except the retained samples ([`Memory`]) that
//! Replay, Prior and Mixup are allowed.
//!
//! # Inputs
//!
//! Classifiers take the *embedding* of an image, following paper C's cascade (section 4.1): a
//! generic embedding model maps an image to a class-probability map over `C`, and the classifier
//! input is its sparse k-hot reciprocal-rank feature (`k = 10`). Here the image descriptor is a
//! trait ([`embedding::ImageDescriptor`]) so the place-recognition module's descriptors can
//! replace the documented stand-in.

pub mod batch;
pub mod blackbox;
pub mod embedding;
pub mod experiment;
pub mod grid;
pub mod memory;
pub mod mlp;
pub mod report;
pub mod sampling;
pub mod sessions;
pub mod synth_data;

pub use batch::Batch;
pub use blackbox::{BlackBox, FnBlackBox, QueryLog};
pub use grid::GridPartition;
pub use memory::Memory;
pub use sampling::{
    Access, PseudoSet, SamplerConfig, Strategy, entropy, lowest_entropy, reciprocal_rank,
    reconstruct, uniform_l1,
};

/// Errors of the continual-learning module.
#[derive(Debug, thiserror::Error)]
pub enum ContinualError {
    /// Array shapes do not fit together.
    #[error("shape: {0}")]
    Shape(String),
    /// A configuration value is out of range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// The data do not support the experiment (too few sessions, classes or samples).
    #[error("data: {0}")]
    Data(String),
    /// A place-recognition descriptor failed.
    #[error(transparent)]
    Place(#[from] flowloop::place_recognition::PlaceError),
    /// Reading or writing a cache file failed.
    #[error(transparent)]
    Format(#[from] flowloop::formats::FormatError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON file is malformed.
    #[error("{path}: {source}")]
    Json {
        /// The file.
        path: std::path::PathBuf,
        /// The underlying error (with line and column).
        source: serde_json::Error,
    },
}

/// Result alias of this module.
pub type Result<T, E = ContinualError> = std::result::Result<T, E>;
