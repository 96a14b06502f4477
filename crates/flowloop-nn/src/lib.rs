//! flowloop's learned networks, on candle.
//!
//! - [`flow`]: the transformer optical-flow backbone of paper A (Twins-style attention,
//!   FlowFormer-style latent cost, iterative decoder), its losses and gradient checks.
//! - [`heads`]: the triple head on that backbone (TartanVO-style pose, flow, MixVPR place
//!   descriptor), batched inference ([`heads::Estimator`]) and the trainer.
//! - [`vpr`]: paper B's place recognizers (APFormer teachers, DSFormer student) on the same
//!   layers, and the ASHT-KD distillation losses.
//!
//! The training *data* (synthetic pairs and places) live in `flowloop-train`; the learned odometry
//! and place recognizer that use these networks live in `flowloop` (feature `learned`).
//!
//! # Features
//! - `cuda`: forward CUDA to candle.

pub mod flow;
pub mod heads;
pub mod vpr;
