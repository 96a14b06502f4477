//! Losses of the triple head.
//!
//! **Up-to-scale pose loss** (after TartanVO / paper A `linear_norm_trans_loss`): with predicted
//! and ground-truth motions `[t; r]` in `pose_std` units,
//! `L_pose = ( mean_b |t/|t| - t*/|t*||_2 + mean|r - r*|_1 ) / 2`: the Euclidean distance of the
//! unit translations (paper A: L1 per component, which traps the head at `t = -t*`, see
//! [`pose_loss`]) and the L1 of the rotation vectors (means over batch and components).
//!
//! **Multi-similarity loss** (Wang et al. 2019, pytorch-metric-learning, as MixVPR and paper A
//! use it) on L2-normalised descriptors with dot-product similarity `S`:
//! `L = mean_i [ (1/alpha) log(1 + sum_{p in P_i} exp(-alpha (S_ip - lambda)))
//!             + (1/beta) log(1 + sum_{n in N_i} exp(beta (S_in - lambda))) ]`
//! over the pairs kept by the multi-similarity miner: a positive `p` of anchor `i` is kept when
//! `S_ip - eps < max_n S_in`, a negative `n` when `S_in + eps > min_p S_ip`. An anchor with no
//! kept pair contributes 0. Paper A: `alpha = 1, beta = 50, lambda = 0, eps = 0.1`.

use candle_core::{DType, Result, Tensor};

/// Parameters of the multi-similarity loss and miner.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MultiSimilarity {
    /// Positive scale.
    pub alpha: f64,
    /// Negative scale.
    pub beta: f64,
    /// Similarity margin `lambda`.
    pub base: f64,
    /// Miner margin.
    pub epsilon: f64,
}

impl Default for MultiSimilarity {
    /// Paper A / MixVPR: alpha 1, beta 50, base 0, miner epsilon 0.1.
    fn default() -> Self {
        Self {
            alpha: 1.0,
            beta: 50.0,
            base: 0.0,
            epsilon: 0.1,
        }
    }
}

/// The multi-similarity loss and the fraction of anchors with at least one mined pair.
#[derive(Clone, Debug)]
pub struct MsLossOutput {
    /// The scalar loss.
    pub loss: Tensor,
    /// Anchors with a mined pair / all anchors (pytorch-metric-learning logs `1 -` this).
    pub mined_fraction: f64,
}

/// The pairs the multi-similarity miner keeps, as row-major `N x N` 0/1 masks `(pos, neg)`.
pub fn mine_pairs(sim: &[f32], labels: &[usize], epsilon: f32) -> (Vec<u8>, Vec<u8>) {
    let n = labels.len();
    let mut pos = vec![0u8; n * n];
    let mut neg = vec![0u8; n * n];
    for i in 0..n {
        let row = &sim[i * n..(i + 1) * n];
        let mut max_neg = f32::NEG_INFINITY;
        let mut min_pos = f32::INFINITY;
        for j in 0..n {
            if j == i {
                continue;
            }
            if labels[j] == labels[i] {
                min_pos = min_pos.min(row[j]);
            } else {
                max_neg = max_neg.max(row[j]);
            }
        }
        for j in 0..n {
            if j == i {
                continue;
            }
            if labels[j] == labels[i] {
                if row[j] - epsilon < max_neg {
                    pos[i * n + j] = 1;
                }
            } else if row[j] + epsilon > min_pos {
                neg[i * n + j] = 1;
            }
        }
    }
    (pos, neg)
}

/// `log(1 + sum_{j: mask} exp(x_ij))` per row, as `[N]`.
fn log1p_sum_exp(x: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let n = x.dim(0)?;
    let big = Tensor::full(-1e30f32, x.shape(), x.device())?.to_dtype(x.dtype())?;
    let xm = mask.where_cond(x, &big)?;
    let zeros = Tensor::zeros((n, 1), x.dtype(), x.device())?;
    let xc = Tensor::cat(&[&xm, &zeros], 1)?;
    let m = xc.max_keepdim(1)?.detach();
    let s = xc.broadcast_sub(&m)?.exp()?.sum_keepdim(1)?.log()?;
    (s + m)?.squeeze(1)
}

/// The multi-similarity loss of L2-normalised descriptors `[N, D]` with place labels.
///
/// # Errors
/// Candle errors, or a label count that differs from `N`.
pub fn multi_similarity_loss(
    descriptors: &Tensor,
    labels: &[usize],
    p: MultiSimilarity,
) -> Result<MsLossOutput> {
    let n = descriptors.dim(0)?;
    if labels.len() != n {
        candle_core::bail!("{} labels for {n} descriptors", labels.len());
    }
    let sim = descriptors.matmul(&descriptors.t()?)?;
    let sv = sim
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let (pos, neg) = mine_pairs(&sv, labels, p.epsilon as f32);
    let mined = (0..n)
        .filter(|&i| (0..n).any(|j| pos[i * n + j] + neg[i * n + j] > 0))
        .count();
    let dev = descriptors.device();
    let pos_m = Tensor::from_vec(pos, (n, n), dev)?;
    let neg_m = Tensor::from_vec(neg, (n, n), dev)?;
    let pos_x = ((&sim - p.base)? * (-p.alpha))?;
    let neg_x = ((&sim - p.base)? * p.beta)?;
    let pos_l = (log1p_sum_exp(&pos_x, &pos_m)? / p.alpha)?;
    let neg_l = (log1p_sum_exp(&neg_x, &neg_m)? / p.beta)?;
    Ok(MsLossOutput {
        loss: (pos_l + neg_l)?.mean_all()?,
        mined_fraction: mined as f64 / n.max(1) as f64,
    })
}

/// The up-to-scale pose loss of predicted and ground-truth motions `[B, 6]` (`[t; r]`, both in
/// `pose_std` units): `(mean_b |t_p/|t_p| - t_g/|t_g||_2 + mean |r_p - r_g|_1) / 2`.
///
/// Deviation from paper A's code (`linear_norm_trans_loss`, L1 per component of the unit
/// translations): on the unit sphere that L1 has a strict local minimum at the antipode
/// `t_p = -t_g` (near it, `L = |e| + 2 - e^2/2` for a tilt `e`: the kinks of the components
/// orthogonal to `t_g` outweigh the vanishing gradient of the parallel one). A first run on
/// forward-moving synthetic routes got stuck there (translation direction error 175 degrees);
/// the Euclidean distance of the unit vectors (the chord, `2 sin(angle / 2)`) has no minimum but
/// `t_p = t_g`.
///
/// # Errors
/// Candle errors (mismatched shapes).
pub fn pose_loss(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    let unit = |t: &Tensor| -> Result<Tensor> {
        let n = (t.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
        t.broadcast_div(&n)
    };
    let tp = unit(&pred.narrow(1, 0, 3)?)?;
    let tg = unit(&gt.narrow(1, 0, 3)?)?;
    let t_loss = ((tp - tg)?.sqr()?.sum_keepdim(1)? + 1e-12)?
        .sqrt()?
        .mean_all()?;
    let r_loss = (pred.narrow(1, 3, 3)? - gt.narrow(1, 3, 3)?)?
        .abs()?
        .mean_all()?;
    (t_loss + r_loss)? / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Direct evaluation of the formula with plain loops.
    fn naive_ms(d: &[Vec<f32>], labels: &[usize], p: MultiSimilarity) -> f64 {
        let n = d.len();
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        let s: Vec<f32> = (0..n * n).map(|k| dot(&d[k / n], &d[k % n])).collect();
        let (pos, neg) = mine_pairs(&s, labels, p.epsilon as f32);
        let mut total = 0.0;
        for i in 0..n {
            let mut sp = 0.0f64;
            let mut sn = 0.0f64;
            for j in 0..n {
                let sij = f64::from(s[i * n + j]);
                if pos[i * n + j] == 1 {
                    sp += (-p.alpha * (sij - p.base)).exp();
                }
                if neg[i * n + j] == 1 {
                    sn += (p.beta * (sij - p.base)).exp();
                }
            }
            total += (1.0 + sp).ln() / p.alpha + (1.0 + sn).ln() / p.beta;
        }
        total / n as f64
    }

    #[test]
    fn multi_similarity_matches_the_formula() {
        let dev = Device::Cpu;
        let raw = Tensor::randn(0f32, 1.0, (8, 5), &dev).unwrap();
        let d = crate::heads::mixer::l2_normalize(&raw).unwrap();
        let labels = [0, 0, 1, 1, 2, 2, 3, 3];
        let p = MultiSimilarity::default();
        let out = multi_similarity_loss(&d, &labels, p).unwrap();
        let got = f64::from(out.loss.to_scalar::<f32>().unwrap());
        let want = naive_ms(&d.to_vec2::<f32>().unwrap(), &labels, p);
        assert!(
            (got - want).abs() < 1e-4 * want.abs().max(1.0),
            "{got} vs {want}"
        );
    }

    #[test]
    fn miner_keeps_only_hard_pairs() {
        // Anchor 0: positive 1 at 0.9, negative 2 at 0.1 (easy: not mined), negative 3 at 0.85
        // (hard, within 0.1 of the positive).
        let s = [
            1.0, 0.9, 0.1, 0.85, //
            0.9, 1.0, 0.0, 0.0, //
            0.1, 0.0, 1.0, 0.0, //
            0.85, 0.0, 0.0, 1.0,
        ];
        let (pos, neg) = mine_pairs(&s, &[0, 0, 1, 2], 0.1);
        assert_eq!(&pos[0..4], &[0, 1, 0, 0]);
        assert_eq!(&neg[0..4], &[0, 0, 0, 1]);
    }

    #[test]
    fn pose_loss_ignores_translation_scale() {
        let dev = Device::Cpu;
        let gt = Tensor::new(&[[1f32, 2.0, 3.0, 0.1, 0.2, 0.3]], &dev).unwrap();
        let pred = Tensor::new(&[[2f32, 4.0, 6.0, 0.1, 0.2, 0.3]], &dev).unwrap();
        let l = pose_loss(&pred, &gt).unwrap().to_scalar::<f32>().unwrap();
        assert!(l.abs() < 1e-6);
        let pred = Tensor::new(&[[1f32, 2.0, 3.0, 0.4, 0.2, 0.3]], &dev).unwrap();
        let l = pose_loss(&pred, &gt).unwrap().to_scalar::<f32>().unwrap();
        // rotation L1 mean = 0.3 / 3 = 0.1, halved.
        assert!((l - 0.05).abs() < 1e-6);
    }

    #[test]
    fn pose_loss_translation_is_the_chord_and_has_no_minimum_at_the_antipode() {
        let dev = Device::Cpu;
        let loss = |t: [f32; 3]| {
            let gt = Tensor::new(&[[0f32, 0.0, 5.0, 0.0, 0.0, 0.0]], &dev).unwrap();
            let pred = Tensor::new(&[[t[0], t[1], t[2], 0.0, 0.0, 0.0]], &dev).unwrap();
            f64::from(pose_loss(&pred, &gt).unwrap().to_scalar::<f32>().unwrap())
        };
        // 90 degrees: chord sqrt(2), halved.
        assert!((loss([3.0, 0.0, 0.0]) - 2f64.sqrt() / 2.0).abs() < 1e-5);
        // Tilting away from the antipode lowers the loss (the chord 2 cos(e / 2) / 2).
        let at = loss([0.0, 0.0, -1.0]);
        assert!((at - 1.0).abs() < 1e-5);
        let e = 0.05f64;
        let tilted = loss([e.sin() as f32, 0.0, -(e.cos() as f32)]);
        assert!((tilted - (e / 2.0).cos()).abs() < 1e-5, "{tilted}");
        assert!(tilted < at);
    }
}
