//! The place-recognition networks of paper B (ASHT-KD): APFormer teachers and the DSFormer
//! student ([`VprNet`]), built from the flow backbone's layers ([`crate::flow::nn`]), and the
//! distillation losses ([`distill`]).
//!
//! Their trainers, the weight files and the `Describer` that runs them in the pipeline live in
//! `flowloop::place_recognition::learned`.

mod blocks;
pub mod distill;
pub mod nets;

pub use nets::{
    Arch, NetOutput, VprNet, VprNetConfig, images_to_tensor, l2_normalize_rows, standardize,
};
