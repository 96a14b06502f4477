//! The ASHT-KD losses (paper B sections III.B-E), on candle tensors.
//!
//! | paper | here |
//! |---|---|
//! | HWGQ quantiser `Q(x) = δ q_i` (eq. 3-4) | [`hwgq_step`], [`hwgq`] |
//! | shared knowledge `S_j = Σ_i softmax(φ^j)_i Q(A_i^j)` (eq. 1) | [`shared_knowledge`] |
//! | best teacher per frame by `Q_F / Q_S` | [`best_teacher`] |
//! | teacher mutual learning `L_ML` (eq. 2) | [`teacher_mutual_loss`] |
//! | attention map `Q = Σ_c \|A_c\|^p` (eq. 9), attention transfer `D_AT` (eq. 8) | [`attention_map`], [`at_distance`] |
//! | soft / hard KD `ℓ_s Σ D(S^t, S^s)`, `ℓ_h Σ D(S^t, η S^s)` (eq. 6-7) | [`kd_loss`] |
//! | symmetric KL mutual learning of the two students (eq. 10-11) | [`symmetric_kl`] |
//! | global and local match losses (eq. 12-13) | [`hardest_positive`] |
//! | cross-entropy matching loss (eq. 14) | [`info_nce`] |
//!
//! Choices the paper leaves open, stated once:
//! - HWGQ is defined for half-wave (non-negative) activations; transformer activations are
//!   signed, so the quantiser is applied to magnitudes and the sign kept:
//!   `Q(x) = sign(x) δ q(|x| / δ)` with `δ` the activations' RMS.
//! - `D` normalises each attention map to unit L2 norm and averages the squared difference over
//!   the map's elements (Zagoruyko and Komodakis' attention transfer); with that, `ℓ_s = 550`
//!   and `ℓ_h = 650` weigh the KD terms like the matching losses. Scaling `S^s` by `η` before
//!   normalisation would cancel, so in the hard term `η` scales the student's *normalised* map:
//!   `D_h = mean((q̂_t − η q̂_s)²) − (1 − η)²/N`, whose gradient is `η` times the soft one (the
//!   constant makes its minimum 0).
//! - Eq. 11 as printed has `KL(p1||p2)` twice; the symmetric form `½(KL(p1||p2) + KL(p2||p1))`
//!   is used, over `softmax(F / τ)` of the descriptors.

use super::blocks::softmax_last;
use candle_core::{D, Result, Tensor};

/// Optimal uniform step `Δ` of the `bits`-bit half-wave Gaussian quantiser (HWGQ): inputs
/// `x <= 0` map to 0, positive inputs to the nearest of the `2^bits − 1` levels
/// `{Δ, 2Δ, ..., (2^bits − 1) Δ}`; `Δ` minimises the mean squared error on a unit Gaussian
/// (golden-section search, the error integrated on a fine grid). For 2 bits this is Cai et al.'s
/// 0.538.
pub fn hwgq_step(bits: u32) -> f64 {
    let levels = (1u64 << bits.clamp(1, 8)) as f64 - 1.0;
    let mse = |step: f64| -> f64 {
        // E[(x - Q(x))^2] for x ~ half-normal, on [0, 8] with 8000 cells.
        let n = 8000;
        let dx = 8.0 / n as f64;
        let mut acc = 0.0;
        for i in 0..n {
            let x = (i as f64 + 0.5) * dx;
            let pdf = (2.0 / std::f64::consts::PI).sqrt() * (-0.5 * x * x).exp();
            let q = (x / step).round().clamp(1.0, levels) * step;
            acc += (x - q).powi(2) * pdf * dx;
        }
        acc
    };
    let (mut a, mut b) = (0.01f64, 4.0f64);
    let g = (5f64.sqrt() - 1.0) / 2.0;
    for _ in 0..80 {
        let c = b - g * (b - a);
        let d = a + g * (b - a);
        if mse(c) < mse(d) {
            b = d;
        } else {
            a = c;
        }
    }
    0.5 * (a + b)
}

/// HWGQ of signed activations (see the [module docs](self)); the result carries no gradient.
///
/// # Errors
/// A candle error on tensor failure.
pub fn hwgq(x: &Tensor, step: f64, bits: u32) -> Result<Tensor> {
    let x = x.detach();
    let levels = (1u64 << bits.clamp(1, 8)) as f64 - 1.0;
    let delta = (x.sqr()?.mean_all()?.to_scalar::<f32>()? as f64)
        .sqrt()
        .max(1e-12);
    let s = delta * step;
    let q = (x.abs()? / s)?.round()?.clamp(1.0, levels)?;
    (q * s)?.mul(&x.sign()?)
}

/// Attention map `Σ_c |A_c|^p` of `[B, C, h, w]` as `[B, h w]` (eq. 9).
///
/// # Errors
/// A candle error on tensor failure.
pub fn attention_map(a: &Tensor, p: i32) -> Result<Tensor> {
    let (b, c, h, w) = a.dims4()?;
    let m = match p {
        1 => a.abs()?,
        2 => a.sqr()?,
        _ => a.abs()?.powf(f64::from(p))?,
    };
    m.reshape((b, c, h * w))?.sum(1)
}

fn unit_rows(q: &Tensor) -> Result<Tensor> {
    let n = (q.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?;
    q.broadcast_div(&n)
}

/// Attention-transfer distance of two `[B, N]` maps with the student map scaled by `eta` after
/// normalisation (1 for the soft term): `mean_b mean_n (q̂_t − η q̂_s)² − (1 − η)² / N` (eq. 8;
/// the constant is the minimum, reached at `q̂_s = q̂_t`, so a perfect student scores 0 whatever
/// `η`; it does not change the gradient).
///
/// # Errors
/// A candle error on a shape mismatch.
pub fn at_distance(q_teacher: &Tensor, q_student: &Tensor, eta: f64) -> Result<Tensor> {
    let n = q_teacher.dim(D::Minus1)?.max(1);
    let t = unit_rows(q_teacher)?;
    let s = (unit_rows(q_student)? * eta)?;
    (t - s)?.sqr()?.mean_all()? - (1.0 - eta).powi(2) / n as f64
}

/// Shared knowledge of `n` teachers at one layer: `Σ_i softmax(φ)_i Q(A_i)` (eq. 1); `phi` is
/// `[n]` (learnable), each `quantized[i]` is `[B, C, h, w]`.
///
/// # Errors
/// A candle error on a shape mismatch.
pub fn shared_knowledge(quantized: &[Tensor], phi: &Tensor) -> Result<Tensor> {
    let w = softmax_last(&phi.unsqueeze(0)?)?.squeeze(0)?;
    let mut acc: Option<Tensor> = None;
    for (i, a) in quantized.iter().enumerate() {
        let term = a.broadcast_mul(&w.narrow(0, i, 1)?.reshape((1, 1, 1, 1))?)?;
        acc = Some(match acc {
            None => term,
            Some(s) => (s + term)?,
        });
    }
    acc.ok_or_else(|| candle_core::Error::Msg("shared knowledge of zero teachers".into()))
}

/// Per frame, the index of the teacher whose attention map is most peaked: the largest ratio of
/// its two largest values `Q_F / Q_S`. `maps[i]` is teacher `i`'s `[B, N]` map.
///
/// # Errors
/// A candle error on tensor failure.
pub fn best_teacher(maps: &[Tensor]) -> Result<Vec<usize>> {
    let mut ratios: Vec<Vec<f32>> = Vec::with_capacity(maps.len());
    for m in maps {
        let rows = m.detach().to_vec2::<f32>()?;
        ratios.push(
            rows.iter()
                .map(|r| {
                    let (mut a, mut b) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
                    for &v in r {
                        if v > a {
                            b = a;
                            a = v;
                        } else if v > b {
                            b = v;
                        }
                    }
                    if b > 0.0 { a / b } else { f32::INFINITY }
                })
                .collect(),
        );
    }
    let frames = ratios.first().map_or(0, Vec::len);
    Ok((0..frames)
        .map(|f| {
            let mut best = 0;
            for i in 1..ratios.len() {
                if ratios[i][f] > ratios[best][f] {
                    best = i;
                }
            }
            best
        })
        .collect())
}

/// Teacher mutual learning (eq. 2): for every frame the non-best teachers' normalised attention
/// maps are pulled (MSE) toward the best teacher's, which is held constant;
/// `(1/n) Σ_{i ≠ best}`, averaged over frames.
///
/// # Errors
/// A candle error on a shape mismatch.
pub fn teacher_mutual_loss(maps: &[Tensor], best: &[usize]) -> Result<Tensor> {
    let n = maps.len();
    let dev = maps
        .first()
        .map(|m| m.device().clone())
        .ok_or_else(|| candle_core::Error::Msg("no teacher maps".into()))?;
    let units: Vec<Tensor> = maps.iter().map(unit_rows).collect::<Result<_>>()?;
    let b = best.len();
    let mut total = Tensor::zeros((), candle_core::DType::F32, &dev)?;
    for i in 0..n {
        // Mask of the frames where teacher i is not the best, and the best maps as targets.
        let mask: Vec<f32> = best
            .iter()
            .map(|&k| if k == i { 0.0 } else { 1.0 })
            .collect();
        let mask = Tensor::from_vec(mask, (b, 1), &dev)?;
        let rows: Vec<Tensor> = best
            .iter()
            .enumerate()
            .map(|(f, &k)| units[k].narrow(0, f, 1))
            .collect::<Result<_>>()?;
        let target = Tensor::cat(&rows, 0)?.detach();
        let d = (&units[i] - target)?
            .sqr()?
            .broadcast_mul(&mask)?
            .mean_all()?;
        total = (total + d)?;
    }
    total / n as f64
}

/// Soft (`eta = 1`) or hard KD loss over the distilled layers: `coef Σ_j D(S_j^t, η S_j^s)`
/// with `D` = [`at_distance`] on attention maps (p = 2).
///
/// # Errors
/// A candle error on a shape mismatch.
pub fn kd_loss(shared: &[Tensor], student: &[Tensor], coef: f64, eta: f64) -> Result<Tensor> {
    let mut acc: Option<Tensor> = None;
    for (t, s) in shared.iter().zip(student) {
        let d = at_distance(&attention_map(t, 2)?, &attention_map(s, 2)?, eta)?;
        acc = Some(match acc {
            None => d,
            Some(a) => (a + d)?,
        });
    }
    let a = acc.ok_or_else(|| candle_core::Error::Msg("no distilled layers".into()))?;
    a * coef
}

/// `½ (KL(p1 || p2) + KL(p2 || p1))` with `p = softmax(F / tau)` over the last dimension of
/// `[B, D]` descriptors, averaged over the batch (eq. 10-11).
///
/// # Errors
/// A candle error on a shape mismatch.
pub fn symmetric_kl(f1: &Tensor, f2: &Tensor, tau: f64) -> Result<Tensor> {
    let l1 = candle_nn::ops::log_softmax(&(f1 / tau)?, D::Minus1)?;
    let l2 = candle_nn::ops::log_softmax(&(f2 / tau)?, D::Minus1)?;
    let p1 = l1.exp()?;
    let p2 = l2.exp()?;
    let kl12 = (&p1 * (&l1 - &l2)?)?.sum(D::Minus1)?;
    let kl21 = (&p2 * (&l2 - &l1)?)?.sum(D::Minus1)?;
    ((kl12 + kl21)? * 0.5)?.mean_all()
}

/// The hardest positive: `max_b mean ||a_b − b_b||²` over the batch of matching pairs (eq. 12
/// on `[B, D]` descriptors, eq. 13 on `[B, C, h, w]` local maps normalised per position).
///
/// # Errors
/// A candle error on a shape mismatch.
pub fn hardest_positive(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let bsz = a.dim(0)?;
    let d = (a - b)?.sqr()?.reshape((bsz, ()))?.sum(1)?;
    d.max(0)
}

/// `[B, C, h, w]` normalised to unit length along `C` at every position.
///
/// # Errors
/// A candle error on tensor failure.
pub fn normalize_positions(m: &Tensor) -> Result<Tensor> {
    let n = (m.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
    m.broadcast_div(&n)
}

/// Symmetric InfoNCE (cross-entropy over the batch) of matching unit descriptors `a[i] ↔ b[i]`
/// with temperature `tau`: the matching loss that pulls views of a place together and pushes
/// other places apart (eq. 14).
///
/// # Errors
/// A candle error on a shape mismatch.
pub fn info_nce(a: &Tensor, b: &Tensor, tau: f64) -> Result<Tensor> {
    let n = a.dim(0)?;
    let logits = (a.matmul(&b.t()?)? / tau)?;
    let labels = Tensor::arange(0u32, n as u32, a.device())?;
    let l1 = candle_nn::loss::cross_entropy(&logits, &labels)?;
    let l2 = candle_nn::loss::cross_entropy(&logits.t()?.contiguous()?, &labels)?;
    (l1 + l2)? * 0.5
}
