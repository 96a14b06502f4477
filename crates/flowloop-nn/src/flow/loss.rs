//! The flow sequence loss (RAFT / FlowFormer).
//!
//! For predictions `f_1..f_N` and ground truth `g` with validity mask `v` (1 where the ground
//! truth is known and `|g| < max_flow`):
//!
//! `L = sum_i gamma^(N-i) * mean_{b,c,y,x}( v * |f_i - g| )`
//!
//! (FlowFormer's `sequence_loss`, `gamma = 0.8`, L1, mean over every element including the
//! masked ones). Paper A weights this term by 1/20 in the total loss.

use candle_core::{Result, Tensor};

/// FlowFormer's gamma.
pub const SEQUENCE_GAMMA: f64 = 0.8;

/// The sequence loss of `predictions` (each `[B, 2, H, W]`) against `gt` `[B, 2, H, W]`;
/// `valid` is `[B, 1, H, W]` of 0/1 (`None`: every pixel counts).
///
/// # Errors
/// Candle errors (mismatched shapes), or an empty prediction list.
pub fn sequence_loss(
    predictions: &[Tensor],
    gt: &Tensor,
    valid: Option<&Tensor>,
    gamma: f64,
) -> Result<Tensor> {
    let n = predictions.len();
    if n == 0 {
        candle_core::bail!("sequence_loss: no predictions");
    }
    let mut total: Option<Tensor> = None;
    for (i, p) in predictions.iter().enumerate() {
        let wgt = gamma.powi((n - i - 1) as i32);
        let d = (p - gt)?.abs()?;
        let d = match valid {
            Some(v) => d.broadcast_mul(v)?,
            None => d,
        };
        let term = (d.mean_all()? * wgt)?;
        total = Some(match total {
            None => term,
            Some(t) => (t + term)?,
        });
    }
    match total {
        Some(t) => Ok(t),
        None => candle_core::bail!("sequence_loss: no predictions"),
    }
}

/// The sequence loss with each pair normalised: for prediction `i` of `n` and pair `b`,
/// `gamma^(n-i-1) * sum(valid |p - gt|_1) / (2 max(sum(valid), 1) max(m_b, 1))`, with `m_b`
/// the pair's mean ground-truth displacement `|gt|_2` over its valid pixels, averaged over the
/// batch. A pair without valid pixels contributes 0. `valid` is `[B, 1, H, W]` of 0/1.
///
/// # Errors
/// Candle errors (mismatched shapes), or an empty prediction list.
pub fn normalised_sequence_loss(
    predictions: &[Tensor],
    gt: &Tensor,
    valid: &Tensor,
    gamma: f64,
) -> Result<Tensor> {
    let n = predictions.len();
    if n == 0 {
        candle_core::bail!("normalised_sequence_loss: no predictions");
    }
    let b = gt.dim(0)?;
    // Per pair: number of valid pixels and mean displacement there.
    let count = valid.flatten_from(1)?.sum(1)?; // [B]
    let mag = gt.sqr()?.sum_keepdim(1)?.sqrt()?.broadcast_mul(valid)?;
    let count_v = count.to_vec1::<f32>()?;
    let mag_v = mag.flatten_from(1)?.sum(1)?.to_vec1::<f32>()?;
    let inv: Vec<f32> = count_v
        .iter()
        .zip(&mag_v)
        .map(|(&c, &m)| {
            if c < 0.5 {
                0.0
            } else {
                1.0 / (2.0 * c * (m / c).max(1.0))
            }
        })
        .collect();
    let inv = Tensor::from_vec(inv, b, gt.device())?.to_dtype(gt.dtype())?;
    let mut total: Option<Tensor> = None;
    for (i, p) in predictions.iter().enumerate() {
        let wgt = gamma.powi((n - i - 1) as i32) / b as f64;
        let d = (p - gt)?
            .abs()?
            .broadcast_mul(valid)?
            .flatten_from(1)?
            .sum(1)?;
        let term = ((d * &inv)?.sum_all()? * wgt)?;
        total = Some(match total {
            None => term,
            Some(t) => (t + term)?,
        });
    }
    match total {
        Some(t) => Ok(t),
        None => candle_core::bail!("normalised_sequence_loss: no predictions"),
    }
}

/// Mean end-point error `mean sqrt(du^2 + dv^2)` over valid pixels of `[B, 2, H, W]` tensors.
///
/// # Errors
/// Candle errors (mismatched shapes).
pub fn end_point_error(pred: &Tensor, gt: &Tensor, valid: Option<&Tensor>) -> Result<f64> {
    let e = (pred - gt)?.sqr()?.sum_keepdim(1)?.sqrt()?;
    match valid {
        Some(v) => {
            let n = v
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
            let s = (e * v)?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
            Ok(if n > 0.0 { s / n } else { 0.0 })
        }
        None => e
            .mean_all()?
            .to_dtype(candle_core::DType::F64)?
            .to_scalar::<f64>(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn sequence_loss_weights_later_predictions_more() {
        let dev = Device::Cpu;
        let gt = Tensor::zeros((1, 2, 2, 2), DType::F32, &dev).unwrap();
        let p1 = Tensor::ones((1, 2, 2, 2), DType::F32, &dev).unwrap();
        let p2 = (Tensor::ones((1, 2, 2, 2), DType::F32, &dev).unwrap() * 2.0).unwrap();
        let l = sequence_loss(&[p1, p2], &gt, None, 0.8)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - (0.8 * 1.0 + 2.0)).abs() < 1e-6);
        // A mask that drops half of the pixels halves the mean.
        let v = Tensor::new(&[[[[1f32, 0.0], [1.0, 0.0]]]], &dev).unwrap();
        let p = Tensor::ones((1, 2, 2, 2), DType::F32, &dev).unwrap();
        let l = sequence_loss(&[p], &gt, Some(&v), 0.8)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - 0.5).abs() < 1e-6);
    }

    #[test]
    fn epe_of_a_3_4_5_error_is_5() {
        let dev = Device::Cpu;
        let gt = Tensor::zeros((1, 2, 1, 1), DType::F32, &dev).unwrap();
        let p = Tensor::new(&[[[[3f32]], [[4.0]]]], &dev).unwrap();
        assert!((end_point_error(&p, &gt, None).unwrap() - 5.0).abs() < 1e-9);
    }
}
