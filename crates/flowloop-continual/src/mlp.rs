//! The place classifier of every robot: a one-hidden-layer MLP (paper C section 5.1 item 3:
//! "multi-layer perceptrons with a 4,096-dimensional hidden layer"), with analytic gradients and
//! a fused AdamW step. Matrix products run on faer's SIMD `matmul`.
//!
//! # Model and loss
//!
//! `z1 = W1 x + b1`, `a1 = relu(z1)`, `z2 = W2 a1 + b2`, `P(y | x) = softmax(z2)`. Supervised
//! training and distillation both minimise the soft cross-entropy over a mini-batch of `B` rows,
//! `L = -(1/B) sum_i sum_y t_i(y) ln softmax(z2_i)(y)`: one-hot targets for supervised training,
//! a teacher's answers for distillation (Hinton et al. 2015 at temperature 1: a black box answers
//! probabilities, not logits).
//!
//! # Gradients (row-major batches `X: B x D`, `T: B x C`)
//!
//! ```text
//! dZ2 = (P * rowsum(T) - T) / B          dW2 = dZ2^T A1    db2 = colsum(dZ2)
//! dA1 = dZ2 W2    dZ1 = dA1 .* [Z1 > 0]  dW1 = dZ1^T X     db1 = colsum(dZ1)
//! ```
//!
//! AdamW (Loshchilov & Hutter, as `torch.optim.AdamW` and candle-nn's `AdamW`): `m <- b1 m +
//! (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`, `w <- w (1 - lr wd) - lr m^ / (sqrt(v^) + eps)` with
//! bias-corrected `m^`, `v^`; one fused pass over each parameter.
//!
//! # Why not candle here
//!
//! The network is two dense layers, so autograd buys nothing, while candle's per-op tensors cost
//! more than the products themselves at this size: on the project machine a training step
//! (batch 64, 100 -> 4096 -> 100) took 27 ms forward, 105 ms backward and 134 ms in
//! `candle_nn::AdamW` (the optimiser alone allocates a dozen 410k-element tensors per parameter
//! per step). `benches/continual.rs` measures this implementation against that candle baseline
//! in one process. Keeping the module free of candle also lets it build without the `learned`
//! feature. Weights are initialised from a ChaCha8 stream with PyTorch's `Linear` default
//! `U(-1/sqrt(fan_in), 1/sqrt(fan_in))` and mini-batches come from the same stream, so training
//! is a deterministic function of data, configuration, seed and thread count.

use super::batch::argmax;
use super::{Batch, BlackBox, ContinualError};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Training parameters of [`PlaceMlp`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MlpConfig {
    /// Hidden width (paper: 4096).
    pub hidden: usize,
    /// Passes over the training set.
    pub epochs: usize,
    /// At least this many optimiser steps, however small the set.
    pub min_steps: usize,
    /// Mini-batch size.
    pub batch: usize,
    /// AdamW learning rate.
    pub lr: f64,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self {
            hidden: 4096,
            epochs: 30,
            min_steps: 40,
            batch: 128,
            lr: 1e-3,
            weight_decay: 1e-4,
        }
    }
}

/// What a training run did.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Training samples.
    pub samples: usize,
    /// Optimiser steps.
    pub steps: usize,
    /// Mean loss over the last epoch's worth of steps.
    pub final_loss: f64,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// Gradients of the four parameters (same layouts as the parameters).
#[derive(Clone, Debug, PartialEq)]
pub struct Gradients {
    /// `dL/dW1`, `hidden x input` row-major.
    pub w1: Vec<f32>,
    /// `dL/db1`.
    pub b1: Vec<f32>,
    /// `dL/dW2`, `classes x hidden` row-major.
    pub w2: Vec<f32>,
    /// `dL/db2`.
    pub b2: Vec<f32>,
}

/// `input -> hidden (ReLU) -> classes` place classifier.
#[derive(Clone, Debug, PartialEq)]
pub struct PlaceMlp {
    input_dim: usize,
    hidden: usize,
    num_classes: usize,
    /// `hidden x input`, row-major.
    w1: Vec<f32>,
    b1: Vec<f32>,
    /// `classes x hidden`, row-major.
    w2: Vec<f32>,
    b2: Vec<f32>,
}

fn par() -> Par {
    Par::rayon(0)
}

/// `dst (m x n) = a (m x k) * b^T` with `b` stored `n x k` row-major.
fn mul_abt(dst: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize) {
    let a = MatRef::from_row_major_slice(a, m, k);
    let bt = MatRef::from_row_major_slice(b, n, k).transpose();
    let d = MatMut::from_row_major_slice_mut(dst, m, n);
    matmul(d, Accum::Replace, a, bt, 1.0f32, par());
}

/// `dst (m x n) = a^T * b` with `a` stored `k x m` and `b` stored `k x n`, row-major.
fn mul_atb(dst: &mut [f32], a: &[f32], b: &[f32], k: usize, m: usize, n: usize) {
    let at = MatRef::from_row_major_slice(a, k, m).transpose();
    let b = MatRef::from_row_major_slice(b, k, n);
    let d = MatMut::from_row_major_slice_mut(dst, m, n);
    matmul(d, Accum::Replace, at, b, 1.0f32, par());
}

/// `dst (m x n) = a (m x k) * b (k x n)`, row-major.
fn mul_ab(dst: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize) {
    let a = MatRef::from_row_major_slice(a, m, k);
    let b = MatRef::from_row_major_slice(b, k, n);
    let d = MatMut::from_row_major_slice_mut(dst, m, n);
    matmul(d, Accum::Replace, a, b, 1.0f32, par());
}

fn add_bias(z: &mut [f32], b: &[f32]) {
    for row in z.chunks_exact_mut(b.len()) {
        for (v, bi) in row.iter_mut().zip(b) {
            *v += bi;
        }
    }
}

fn softmax_rows(z: &mut [f32], c: usize) {
    for row in z.chunks_exact_mut(c) {
        let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut s = 0.0;
        for v in row.iter_mut() {
            *v = (*v - m).exp();
            s += *v;
        }
        for v in row.iter_mut() {
            *v /= s;
        }
    }
}

fn col_sums(x: &[f32], cols: usize) -> Vec<f32> {
    let mut s = vec![0.0; cols];
    for row in x.chunks_exact(cols) {
        for (a, v) in s.iter_mut().zip(row) {
            *a += v;
        }
    }
    s
}

/// Adam moments of one parameter.
struct Moments {
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Moments {
    fn new(n: usize) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }
}

/// One fused AdamW step on `w` (see the module docs).
fn adamw(w: &mut [f32], g: &[f32], mo: &mut Moments, lr: f32, wd: f32, t: i32) {
    let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
    let c1 = 1.0 - b1.powi(t);
    let c2 = 1.0 - b2.powi(t);
    let decay = 1.0 - lr * wd;
    w.par_chunks_mut(8192)
        .zip(g.par_chunks(8192))
        .zip(mo.m.par_chunks_mut(8192))
        .zip(mo.v.par_chunks_mut(8192))
        .for_each(|(((w, g), m), v)| {
            for i in 0..w.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let mh = m[i] / c1;
                let vh = v[i] / c2;
                w[i] = w[i] * decay - lr * mh / (vh.sqrt() + eps);
            }
        });
}

impl PlaceMlp {
    /// A freshly initialised network (seeded).
    ///
    /// # Errors
    /// [`ContinualError::InvalidConfig`] for a zero dimension.
    pub fn new(
        input_dim: usize,
        hidden: usize,
        num_classes: usize,
        seed: u64,
    ) -> Result<Self, ContinualError> {
        if input_dim == 0 || hidden == 0 || num_classes == 0 {
            return Err(ContinualError::InvalidConfig(format!(
                "MLP {input_dim} -> {hidden} -> {num_classes} has a zero dimension"
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut uniform = |n: usize, fan_in: usize| -> Vec<f32> {
            let a = 1.0 / (fan_in as f32).sqrt();
            (0..n).map(|_| rng.random_range(-a..a)).collect()
        };
        let w1 = uniform(hidden * input_dim, input_dim);
        let b1 = uniform(hidden, input_dim);
        let w2 = uniform(num_classes * hidden, hidden);
        let b2 = uniform(num_classes, hidden);
        Ok(Self {
            input_dim,
            hidden,
            num_classes,
            w1,
            b1,
            w2,
            b2,
        })
    }

    /// Input dimension.
    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    /// Hidden width.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Number of output classes.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// Number of parameters.
    pub fn parameter_count(&self) -> usize {
        self.w1.len() + self.b1.len() + self.w2.len() + self.b2.len()
    }

    fn check_input(&self, x: &Batch) -> Result<(), ContinualError> {
        if x.dim() != self.input_dim {
            return Err(ContinualError::Shape(format!(
                "inputs of dimension {} given to a classifier of input dimension {}",
                x.dim(),
                self.input_dim
            )));
        }
        Ok(())
    }

    /// Hidden pre-activations `Z1` and class probabilities `P` of `rows` row-major inputs.
    fn forward(&self, x: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (d, h, c) = (self.input_dim, self.hidden, self.num_classes);
        let mut z1 = vec![0.0; rows * h];
        mul_abt(&mut z1, x, &self.w1, rows, d, h);
        add_bias(&mut z1, &self.b1);
        let a1: Vec<f32> = z1.iter().map(|v| v.max(0.0)).collect();
        let mut z2 = vec![0.0; rows * c];
        mul_abt(&mut z2, &a1, &self.w2, rows, h, c);
        add_bias(&mut z2, &self.b2);
        softmax_rows(&mut z2, c);
        (z1, a1, z2)
    }

    /// `P(y | x)` for every row of `x`.
    ///
    /// # Errors
    /// [`ContinualError::Shape`] for a wrong input dimension.
    pub fn predict(&self, x: &Batch) -> Result<Batch, ContinualError> {
        self.check_input(x)?;
        let mut out = Vec::with_capacity(x.rows() * self.num_classes);
        for chunk in x.as_slice().chunks(1024 * self.input_dim) {
            let (_, _, p) = self.forward(chunk, chunk.len() / self.input_dim);
            out.extend(p);
        }
        Batch::new(self.num_classes, out)
    }

    /// Mean soft cross-entropy of `x` against `targets` and its gradients.
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if the shapes do not match the network.
    pub fn loss_and_gradients(
        &self,
        x: &Batch,
        targets: &Batch,
    ) -> Result<(f64, Gradients), ContinualError> {
        self.check_input(x)?;
        if targets.dim() != self.num_classes || targets.rows() != x.rows() || x.is_empty() {
            return Err(ContinualError::Shape(format!(
                "{} targets of dimension {} for {} inputs and {} classes",
                targets.rows(),
                targets.dim(),
                x.rows(),
                self.num_classes
            )));
        }
        let (b, d, h, c) = (x.rows(), self.input_dim, self.hidden, self.num_classes);
        let (z1, a1, p) = self.forward(x.as_slice(), b);
        let t = targets.as_slice();
        let mut loss = 0.0f64;
        let mut dz2 = vec![0.0f32; b * c];
        let inv_b = 1.0 / b as f32;
        for i in 0..b {
            let (pr, tr) = (&p[i * c..(i + 1) * c], &t[i * c..(i + 1) * c]);
            let st: f32 = tr.iter().sum();
            for y in 0..c {
                if tr[y] > 0.0 {
                    loss -= f64::from(tr[y]) * f64::from(pr[y].max(1e-30)).ln();
                }
                dz2[i * c + y] = (pr[y] * st - tr[y]) * inv_b;
            }
        }
        loss /= b as f64;
        let mut gw2 = vec![0.0; c * h];
        mul_atb(&mut gw2, &dz2, &a1, b, c, h);
        let gb2 = col_sums(&dz2, c);
        let mut dz1 = vec![0.0; b * h];
        mul_ab(&mut dz1, &dz2, &self.w2, b, c, h);
        for (g, z) in dz1.iter_mut().zip(&z1) {
            if *z <= 0.0 {
                *g = 0.0;
            }
        }
        let mut gw1 = vec![0.0; h * d];
        mul_atb(&mut gw1, &dz1, x.as_slice(), b, h, d);
        let gb1 = col_sums(&dz1, h);
        Ok((
            loss,
            Gradients {
                w1: gw1,
                b1: gb1,
                w2: gw2,
                b2: gb2,
            },
        ))
    }

    /// Trains a fresh network on hard labels (`labels[i]` is the class of row `i`).
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if the labels do not match the rows or a label is out of range;
    /// [`ContinualError::InvalidConfig`] for an empty set.
    pub fn train_supervised(
        x: &Batch,
        labels: &[usize],
        num_classes: usize,
        cfg: &MlpConfig,
        seed: u64,
    ) -> Result<(Self, TrainReport), ContinualError> {
        if labels.len() != x.rows() {
            return Err(ContinualError::Shape(format!(
                "{} labels for {} samples",
                labels.len(),
                x.rows()
            )));
        }
        let mut t = vec![0.0f32; labels.len() * num_classes];
        for (i, &c) in labels.iter().enumerate() {
            if c >= num_classes {
                return Err(ContinualError::Shape(format!(
                    "label {c} of sample {i} is not below {num_classes}"
                )));
            }
            t[i * num_classes + c] = 1.0;
        }
        let targets = Batch::new(num_classes.max(1), t)?;
        Self::train_distill(x, &targets, cfg, seed)
    }

    /// Trains a fresh network on soft targets (distillation: `targets` row `i` is a teacher's
    /// `P(y | x_i)`).
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if the row counts differ; [`ContinualError::InvalidConfig`] for
    /// an empty set.
    pub fn train_distill(
        x: &Batch,
        targets: &Batch,
        cfg: &MlpConfig,
        seed: u64,
    ) -> Result<(Self, TrainReport), ContinualError> {
        let start = Instant::now();
        if x.rows() != targets.rows() {
            return Err(ContinualError::Shape(format!(
                "{} inputs for {} targets",
                x.rows(),
                targets.rows()
            )));
        }
        if x.is_empty() {
            return Err(ContinualError::InvalidConfig(
                "cannot train a classifier on an empty set".into(),
            ));
        }
        let n = x.rows();
        let mut model = Self::new(x.dim(), cfg.hidden, targets.dim(), seed)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_ba7c_4000_0001);
        let mut moments = [
            Moments::new(model.w1.len()),
            Moments::new(model.b1.len()),
            Moments::new(model.w2.len()),
            Moments::new(model.b2.len()),
        ];
        let batch = cfg.batch.clamp(1, n);
        let per_epoch = n.div_ceil(batch);
        let steps = (cfg.epochs * per_epoch).max(cfg.min_steps).max(1);
        let mut order: Vec<usize> = (0..n).collect();
        let mut pos = n;
        let mut recent = std::collections::VecDeque::with_capacity(per_epoch);
        let (lr, wd) = (cfg.lr as f32, cfg.weight_decay as f32);
        for step in 0..steps {
            if pos + batch > n {
                order.shuffle(&mut rng);
                pos = 0;
            }
            let idx = &order[pos..pos + batch];
            pos += batch;
            let (loss, g) = model.loss_and_gradients(&x.select(idx), &targets.select(idx))?;
            let t = i32::try_from(step + 1).unwrap_or(i32::MAX);
            let [m1, m2, m3, m4] = &mut moments;
            adamw(&mut model.w1, &g.w1, m1, lr, wd, t);
            adamw(&mut model.b1, &g.b1, m2, lr, wd, t);
            adamw(&mut model.w2, &g.w2, m3, lr, wd, t);
            adamw(&mut model.b2, &g.b2, m4, lr, wd, t);
            if recent.len() == per_epoch {
                recent.pop_front();
            }
            recent.push_back(loss);
        }
        let final_loss = recent.iter().sum::<f64>() / recent.len().max(1) as f64;
        let report = TrainReport {
            samples: n,
            steps,
            final_loss,
            seconds: start.elapsed().as_secs_f64(),
        };
        Ok((model, report))
    }

    /// Top-1 accuracy on labelled samples (`0` for an empty set).
    ///
    /// # Errors
    /// As [`PlaceMlp::predict`].
    pub fn top1(&self, x: &Batch, labels: &[usize]) -> Result<f64, ContinualError> {
        if x.is_empty() {
            return Ok(0.0);
        }
        let p = self.predict(x)?;
        let hits = p
            .iter()
            .zip(labels)
            .filter(|(row, c)| argmax(row) == **c)
            .count();
        Ok(hits as f64 / x.rows() as f64)
    }

    /// Mutable access to parameter `k` (0: `W1`, 1: `b1`, 2: `W2`, 3: `b2`), for gradient checks.
    #[doc(hidden)]
    pub fn parameter_mut(&mut self, k: usize) -> Option<&mut [f32]> {
        match k {
            0 => Some(&mut self.w1),
            1 => Some(&mut self.b1),
            2 => Some(&mut self.w2),
            3 => Some(&mut self.b2),
            _ => None,
        }
    }
}

impl BlackBox for PlaceMlp {
    fn query(&self, inputs: &Batch) -> Result<Batch, ContinualError> {
        self.predict(inputs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy() -> (Batch, Batch) {
        let x = Batch::new(3, vec![1.0, 0.0, 0.5, 0.0, 1.0, 0.25, 0.3, 0.3, 1.0]).unwrap();
        let t = Batch::new(2, vec![0.9, 0.1, 0.2, 0.8, 0.5, 0.5]).unwrap();
        (x, t)
    }

    #[test]
    fn analytic_gradients_match_finite_differences() {
        let (x, t) = toy();
        let mut m = PlaceMlp::new(3, 5, 2, 7).unwrap();
        let (_, g) = m.loss_and_gradients(&x, &t).unwrap();
        let grads = [g.w1, g.b1, g.w2, g.b2];
        for (k, gk) in grads.iter().enumerate() {
            assert!(
                gk.iter().any(|&v| v != 0.0),
                "parameter {k} has a zero gradient"
            );
            for (j, &gj) in gk.iter().enumerate() {
                // Central differences in f32 (step 1e-2); tolerance 1e-3 absolute.
                let h = 1e-2f32;
                let w0 = m.parameter_mut(k).unwrap()[j];
                m.parameter_mut(k).unwrap()[j] = w0 + h;
                let lp = m.loss_and_gradients(&x, &t).unwrap().0;
                m.parameter_mut(k).unwrap()[j] = w0 - h;
                let lm = m.loss_and_gradients(&x, &t).unwrap().0;
                m.parameter_mut(k).unwrap()[j] = w0;
                let fd = ((lp - lm) / (2.0 * f64::from(h))) as f32;
                assert!(
                    (fd - gj).abs() < 1e-3,
                    "parameter {k} entry {j}: analytic {gj} vs finite difference {fd}"
                );
            }
        }
    }

    #[test]
    fn distillation_fits_soft_targets_and_is_deterministic() {
        let (x, t) = toy();
        let cfg = MlpConfig {
            hidden: 32,
            epochs: 300,
            min_steps: 0,
            batch: 3,
            lr: 1e-2,
            weight_decay: 0.0,
        };
        let (m, rep) = PlaceMlp::train_distill(&x, &t, &cfg, 3).unwrap();
        // The minimum of the soft cross-entropy is the mean target entropy.
        let h_min: f64 = t
            .iter()
            .map(|r| f64::from(super::super::entropy(r)))
            .sum::<f64>()
            / 3.0;
        assert!(
            rep.final_loss < h_min + 0.01,
            "{} vs {h_min}",
            rep.final_loss
        );
        let p = m.predict(&x).unwrap();
        for (a, b) in p.as_slice().iter().zip(t.as_slice()) {
            assert!((a - b).abs() < 0.05, "{a} vs {b}");
        }
        let (m2, _) = PlaceMlp::train_distill(&x, &t, &cfg, 3).unwrap();
        assert_eq!(m2, m);
    }
}
