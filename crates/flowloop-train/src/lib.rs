//! Training data for flowloop's networks, generated from the synthetic city
//! ([`flowloop_synth`]): what the trainers of [`flowloop::heads`] and
//! [`flowloop::place_recognition::learned`] consume.
//!
//! - [`SynthData`]: the triple head's batches (VO pairs, place batches, layered flow pairs), a
//!   [`TrainingData`](flowloop::heads::TrainingData) that is a function of `(seed, step)`.
//! - [`layered_pair`] and its variants: FlyingChairs-style flow pairs of textured layers.
//! - [`places`]: aligned place banks (day / dusk / night / winter from the same pose) and day /
//!   night traversals for the place recognizers.
//!
//! - [`monitor`]: the synthetic `fast` route run through the whole pipeline with a weight
//!   file, paper A's large-displacement case, as a training monitor.
//!
//! The trainers themselves live beside the networks (`flowloop-nn`,
//! `flowloop::place_recognition::learned`); this crate only adds the data that needs the
//! synthetic world (and so parry3d), which an embedder of `flowloop` never compiles.

mod flow_synth;
mod layered;
pub mod monitor;
pub mod places;

pub use flow_synth::{SynthData, SynthDataConfig};
pub use layered::{
    Textures, layered_pair, layered_pair_from, layered_pair_scaled, photo_bank, texture_bank,
};
