//! Robust kernels on the squared whitened residual `s = ‖r‖²` of an edge, used by iteratively
//! re-weighted least squares: the cost is `ρ(s)` and the Gauss-Newton weight is `ρ'(s)`.
//!
//! Every kernel takes its threshold `c²` in the same squared units as `s`:
//!
//! | kernel | `ρ(s)` | `ρ'(s)` |
//! |---|---|---|
//! | Huber | `s` for `s ≤ c²`, else `2c√s − c²` | `min(1, c/√s)` |
//! | Cauchy | `c² ln(1 + s/c²)` | `1 / (1 + s/c²)` |
//! | Geman-McClure | `c² s / (c² + s)` | `c⁴ / (c² + s)²` |
//! | DCS (Agarwal et al. 2013), `Φ = c²` | `s` for `s ≤ Φ`, else `Φ(3s − Φ)/(Φ + s)` | `min(1, (2Φ/(Φ + s))²)` |
//!
//! Graduated non-convexity (Yang et al., RA-L 2020) uses the Geman-McClure surrogate
//! `ρ_μ(s) = μc² s / (μc² + s)`, starting with `μ` large (nearly least squares) and dividing it by
//! a constant factor until `μ = 1`, the plain Geman-McClure kernel.

/// A robust kernel with its threshold `c²` (squared whitened-residual units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RobustKernel {
    /// Huber.
    Huber(f64),
    /// Cauchy (Lorentzian).
    Cauchy(f64),
    /// Geman-McClure.
    GemanMcClure(f64),
    /// Dynamic covariance scaling with `Φ = c²`.
    Dcs(f64),
}

impl RobustKernel {
    /// The threshold `c²`.
    pub fn threshold(&self) -> f64 {
        match *self {
            Self::Huber(c2) | Self::Cauchy(c2) | Self::GemanMcClure(c2) | Self::Dcs(c2) => c2,
        }
    }

    /// `ρ(s)`.
    pub fn cost(&self, s: f64) -> f64 {
        match *self {
            Self::Huber(c2) => {
                if s <= c2 {
                    s
                } else {
                    2.0 * (c2 * s).sqrt() - c2
                }
            }
            Self::Cauchy(c2) => c2 * (s / c2).ln_1p(),
            Self::GemanMcClure(c2) => c2 * s / (c2 + s),
            Self::Dcs(phi) => {
                if s <= phi {
                    s
                } else {
                    phi * (3.0 * s - phi) / (phi + s)
                }
            }
        }
    }

    /// `ρ'(s)`, the IRLS weight.
    pub fn weight(&self, s: f64) -> f64 {
        match *self {
            Self::Huber(c2) => {
                if s <= c2 {
                    1.0
                } else {
                    (c2 / s).sqrt()
                }
            }
            Self::Cauchy(c2) => 1.0 / (1.0 + s / c2),
            Self::GemanMcClure(c2) => {
                let d = c2 + s;
                c2 * c2 / (d * d)
            }
            Self::Dcs(phi) => {
                let k = 2.0 * phi / (phi + s);
                (k * k).min(1.0)
            }
        }
    }
}

/// Graduated non-convexity settings (Geman-McClure surrogate).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GncParams {
    /// Threshold `c²` of the final Geman-McClure kernel.
    pub threshold: f64,
    /// Factor `μ` is divided by after each stage.
    pub mu_step: f64,
    /// Most Levenberg-Marquardt iterations per stage (the last stage runs to convergence).
    pub inner_iterations: usize,
}

/// How loop edges are robustified.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Robust {
    /// Plain least squares.
    #[default]
    None,
    /// One kernel from the start (IRLS inside Levenberg-Marquardt).
    Kernel(RobustKernel),
    /// Graduated non-convexity.
    Gnc(GncParams),
}

/// The 99% quantile of the χ² distribution with `dof` degrees of freedom (table for the
/// dimensions used here; Wilson-Hilferty approximation otherwise).
pub fn chi2_99(dof: usize) -> f64 {
    match dof {
        1 => 6.635,
        2 => 9.210,
        3 => 11.345,
        4 => 13.277,
        5 => 15.086,
        6 => 16.812,
        7 => 18.475,
        _ => {
            let k = dof as f64;
            let z = 2.326_347_874;
            let a = 2.0 / (9.0 * k);
            k * (1.0 - a + z * a.sqrt()).powi(3)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_are_derivatives_of_costs() {
        let kernels = [
            RobustKernel::Huber(4.0),
            RobustKernel::Cauchy(4.0),
            RobustKernel::GemanMcClure(4.0),
            RobustKernel::Dcs(4.0),
        ];
        for k in kernels {
            for &s in &[0.1, 1.0, 3.9, 4.1, 10.0, 1e3] {
                let h = 1e-6 * s;
                let fd = (k.cost(s + h) - k.cost(s - h)) / (2.0 * h);
                assert!(
                    (fd - k.weight(s)).abs() < 1e-6,
                    "{k:?} s={s}: {fd} vs {}",
                    k.weight(s)
                );
            }
            // Near zero every kernel is least squares.
            assert!((k.cost(1e-8) - 1e-8).abs() < 1e-12);
        }
    }

    #[test]
    fn chi2_table_matches_approximation() {
        for dof in 1..=7 {
            let k = dof as f64;
            let a = 2.0 / (9.0 * k);
            let approx = k * (1.0 - a + 2.326_347_874 * a.sqrt()).powi(3);
            assert!(
                (approx - chi2_99(dof)).abs() / chi2_99(dof) < 0.03,
                "dof {dof}"
            );
        }
    }
}
