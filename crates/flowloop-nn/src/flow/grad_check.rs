//! Finite-difference checks of analytic gradients (tests only).

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

/// Largest absolute difference between the analytic gradient of `var` in `grads` and central
/// differences (step `1e-6`) of `objective`, relative to the largest finite difference, over
/// every `stride`-th entry of `var`. `objective` evaluates the scalar objective with `var`
/// replaced by its argument (f64 tensors, for exact differences).
pub(crate) fn max_relative_error(
    var: &Var,
    grads: &GradStore,
    stride: usize,
    objective: impl Fn(&Tensor) -> f64,
) -> f64 {
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let g = flat(grads.get(var.as_tensor()).expect("no gradient"));
    let base = flat(var.as_tensor());
    let shape = var.as_tensor().shape().clone();
    let eps = 1e-6;
    let (mut max_err, mut max_fd) = (0.0f64, 0.0f64);
    for k in (0..base.len()).step_by(stride.max(1)) {
        let at = |d: f64| {
            let mut v = base.clone();
            v[k] += d;
            objective(&Tensor::from_vec(v, &shape, var.as_tensor().device()).unwrap())
        };
        let fd = (at(eps) - at(-eps)) / (2.0 * eps);
        max_err = max_err.max((fd - g[k]).abs());
        max_fd = max_fd.max(fd.abs());
    }
    max_err / max_fd.max(1e-12)
}
