//! A compressed retrieval index over a [`DescriptorDatabase`]: PCA projection to a lower
//! dimension, 8-bit codes, and exact re-ranking of a short list.
//!
//! # Method
//!
//! Fit on a sample of the database: mean `μ` and the top `p` eigenvectors `P` (`p x d`, rows
//! orthonormal) of the sample covariance. An entry is stored as the code
//! `c_x = round(z_x / s)` of `z_x = P (x - μ)`, with one scale per component `s_j` (the largest
//! `|z_j|` of the sample over 127, values clamped to `[-127, 127]`). For a unit query `q`,
//!
//! ```text
//! q · x = q · μ + (P q) · z_x + q · r_x      (r_x: the part of x outside the subspace)
//! ```
//!
//! The first term is the same for every entry, so entries are ranked by `(P q) · z_x`, computed
//! as the integer dot product of `c_x` with the query weights `w_j = (P q)_j s_j` quantised to
//! `i16` (`i16 x i8 -> i32`, auto-vectorised). The [`IndexParams::shortlist`] best are re-scored
//! exactly against the `f32` descriptors, so returned scores are exact cosines; what is lost is
//! the recall of true neighbours that fall outside the short list (`q · r_x` large).
//!
//! With [`IndexParams::whiten`], `z_j` is divided by `sqrt(λ_j)` (PCA whitening); ranking is then
//! by the whitened inner product in the short-list stage, which is a different similarity (used
//! by some VPR systems as a learned metric), still followed by exact re-ranking.
//!
//! Cost per query: `p` bytes per entry instead of `4 d` (256 vs 9216 at d = 2304, p = 256), plus
//! `shortlist x d` exact dot products.

use super::PlaceError;
use super::database::{DescriptorDatabase, QueryOptions, dot, l2_normalize};
use super::topk::{Match, TopK};
use rand::SeedableRng;
use rand::seq::index::sample;
use rayon::prelude::*;

/// Entries per rayon task in the code scan.
const CODE_CHUNK: usize = 4096;

/// Parameters of [`CompressedIndex::build`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IndexParams {
    /// Dimension after PCA.
    pub dims: usize,
    /// Divide components by the square root of their eigenvalue.
    pub whiten: bool,
    /// Candidates re-ranked exactly.
    pub shortlist: usize,
    /// Rows of the database used to fit the PCA (all when smaller).
    pub train_rows: usize,
    /// Seed of the row sample.
    pub seed: u64,
}

impl Default for IndexParams {
    fn default() -> Self {
        Self {
            dims: 256,
            whiten: false,
            shortlist: 128,
            train_rows: 10_000,
            seed: 0,
        }
    }
}

/// PCA + int8 codes with exact re-ranking (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct CompressedIndex {
    params: IndexParams,
    dim: usize,
    mean: Vec<f32>,
    /// `p x d`, row-major (already divided by `sqrt(λ)` when whitening).
    proj: Vec<f32>,
    /// Per-component quantisation scale.
    scale: Vec<f32>,
    /// `n x p` codes.
    codes: Vec<i8>,
    /// Eigenvalues of the kept components, descending.
    eigenvalues: Vec<f32>,
}

impl CompressedIndex {
    /// Fits the PCA on (a sample of) `db` and encodes every entry.
    ///
    /// # Errors
    /// [`PlaceError::Params`] if the database is empty, `dims` is 0 or larger than the
    /// dimension, or the eigendecomposition fails.
    pub fn build(db: &DescriptorDatabase, params: IndexParams) -> Result<Self, PlaceError> {
        let d = db.dim();
        let n = db.len();
        let p = params.dims;
        if n < 2 || p == 0 || p > d {
            return Err(PlaceError::Params(format!(
                "compressed index needs at least 2 entries and 1 <= dims <= {d} (got {n} entries, dims {p})"
            )));
        }
        let rows: Vec<usize> = if n <= params.train_rows {
            (0..n).collect()
        } else {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(params.seed);
            let mut r = sample(&mut rng, n, params.train_rows).into_vec();
            r.sort_unstable();
            r
        };
        let m = rows.len();
        let data = db.matrix();
        // Mean and centred sample.
        let mut mean = vec![0.0f64; d];
        for &r in &rows {
            for (acc, &x) in mean.iter_mut().zip(&data[r * d..(r + 1) * d]) {
                *acc += f64::from(x);
            }
        }
        let mean: Vec<f32> = mean.iter().map(|&x| (x / m as f64) as f32).collect();
        let mut x = vec![0.0f32; m * d];
        for (k, &r) in rows.iter().enumerate() {
            for j in 0..d {
                x[k * d + j] = data[r * d + j] - mean[j];
            }
        }
        // Covariance C = X^T X / m (d x d).
        let xm = faer::MatRef::from_row_major_slice(&x, m, d);
        let mut cov = faer::Mat::<f32>::zeros(d, d);
        faer::linalg::matmul::matmul(
            cov.as_mut(),
            faer::Accum::Replace,
            xm.transpose(),
            xm,
            1.0 / m as f32,
            faer::Par::rayon(0),
        );
        let cov64 = faer::Mat::<f64>::from_fn(d, d, |i, j| f64::from(cov[(i, j)]));
        let evd = cov64
            .self_adjoint_eigen(faer::Side::Lower)
            .map_err(|e| PlaceError::Params(format!("eigendecomposition failed: {e:?}")))?;
        let u = evd.U();
        let s = evd.S().column_vector();
        // Eigenvalues ascend: take the last p, largest first.
        let mut proj = vec![0.0f32; p * d];
        let mut eigenvalues = Vec::with_capacity(p);
        for k in 0..p {
            let col = d - 1 - k;
            let lambda = s[col].max(0.0);
            eigenvalues.push(lambda as f32);
            let w = if params.whiten {
                1.0 / (lambda + 1e-12).sqrt()
            } else {
                1.0
            };
            for j in 0..d {
                proj[k * d + j] = (u[(j, col)] * w) as f32;
            }
        }
        let mut index = Self {
            params,
            dim: d,
            mean,
            proj,
            scale: vec![1.0; p],
            codes: Vec::new(),
            eigenvalues,
        };
        // Quantisation scales from the sample's projections.
        let mut maxabs = vec![0.0f32; p];
        for &r in &rows {
            let z = index.project_centered(&data[r * d..(r + 1) * d]);
            for (a, v) in maxabs.iter_mut().zip(&z) {
                *a = a.max(v.abs());
            }
        }
        index.scale = maxabs
            .iter()
            .map(|&a| if a > 0.0 { a / 127.0 } else { 1.0 })
            .collect();
        index.codes = data
            .par_chunks(d)
            .flat_map_iter(|row| index.encode(row))
            .collect();
        Ok(index)
    }

    /// The parameters used.
    pub fn params(&self) -> &IndexParams {
        &self.params
    }

    /// Number of encoded entries.
    pub fn len(&self) -> usize {
        self.codes.len() / self.params.dims.max(1)
    }

    /// True if no entry is encoded.
    pub fn is_empty(&self) -> bool {
        self.codes.is_empty()
    }

    /// Eigenvalues of the kept components, largest first.
    pub fn eigenvalues(&self) -> &[f32] {
        &self.eigenvalues
    }

    /// Bytes of the codes (what one query scans).
    pub fn code_bytes(&self) -> usize {
        self.codes.len()
    }

    /// `P (x - μ)`.
    fn project_centered(&self, x: &[f32]) -> Vec<f32> {
        let d = self.dim;
        let c: Vec<f32> = x.iter().zip(&self.mean).map(|(a, b)| a - b).collect();
        self.proj.chunks_exact(d).map(|row| dot(row, &c)).collect()
    }

    fn encode(&self, x: &[f32]) -> Vec<i8> {
        self.project_centered(x)
            .iter()
            .zip(&self.scale)
            .map(|(&z, &s)| (z / s).round().clamp(-127.0, 127.0) as i8)
            .collect()
    }

    /// Encodes a new entry (already added to the database, unit norm) with the fitted PCA.
    ///
    /// # Errors
    /// [`PlaceError::Dimension`] on a wrong length.
    pub fn add(&mut self, unit_descriptor: &[f32]) -> Result<(), PlaceError> {
        if unit_descriptor.len() != self.dim {
            return Err(PlaceError::Dimension {
                expected: self.dim,
                found: unit_descriptor.len(),
            });
        }
        let c = self.encode(unit_descriptor);
        self.codes.extend_from_slice(&c);
        Ok(())
    }

    /// Integer query weights `w` and their scale: `(P q)_j s_j ≈ w_j * scale`.
    fn weights(&self, q: &[f32]) -> (Vec<i16>, f32) {
        let d = self.dim;
        let pq: Vec<f32> = self
            .proj
            .chunks_exact(d)
            .zip(&self.scale)
            .map(|(row, &s)| dot(row, q) * s)
            .collect();
        let maxabs = pq.iter().fold(0.0f32, |a, &v| a.max(v.abs()));
        let ws = if maxabs > 0.0 { maxabs / 32767.0 } else { 1.0 };
        (
            pq.iter()
                .map(|&v| (v / ws).round().clamp(-32767.0, 32767.0) as i16)
                .collect(),
            ws,
        )
    }

    fn check(&self, db: &DescriptorDatabase) -> Result<(), PlaceError> {
        if db.dim() != self.dim || db.len() != self.len() {
            return Err(PlaceError::Params(format!(
                "index ({} x {}) does not match the database ({} x {})",
                self.len(),
                self.dim,
                db.len(),
                db.dim()
            )));
        }
        Ok(())
    }

    /// Short list of `shortlist` candidates by code score for each query weight vector.
    fn shortlists(
        &self,
        db: &DescriptorDatabase,
        weights: &[Vec<i16>],
        opts: &QueryOptions,
    ) -> Vec<TopK> {
        let p = self.params.dims;
        let l = self.params.shortlist.max(opts.k);
        let filtered =
            opts.temporal.is_some() || opts.spatial.is_some() || opts.before_id.is_some();
        let nq = weights.len();
        self.codes
            .par_chunks(CODE_CHUNK * p)
            .enumerate()
            .fold(
                || vec![TopK::new(l); nq],
                |mut tops, (c, block)| {
                    for (top, w) in tops.iter_mut().zip(weights) {
                        for (r, code) in block.chunks_exact(p).enumerate() {
                            let id = c * CODE_CHUNK + r;
                            let s = dot_i16_i8(w, code) as f32;
                            if s < top.threshold() || (filtered && !db.admits(id, opts)) {
                                continue;
                            }
                            top.push(id, s);
                        }
                    }
                    tops
                },
            )
            .reduce(
                || vec![TopK::new(l); nq],
                |mut a, b| {
                    for (x, y) in a.iter_mut().zip(b) {
                        x.merge(y);
                    }
                    a
                },
            )
    }

    fn rerank(db: &DescriptorDatabase, q: &[f32], short: TopK, opts: &QueryOptions) -> Vec<Match> {
        let mut top = TopK::new(opts.k);
        for m in short.into_sorted() {
            if let Some(x) = db.descriptor(m.id) {
                top.push(m.id, dot(x, q));
            }
        }
        top.into_sorted()
            .into_iter()
            .filter(|m| m.score >= opts.min_score)
            .collect()
    }

    /// Top-`opts.k` of `query` in `db` (which this index encodes), with exact scores.
    ///
    /// # Errors
    /// [`PlaceError::Params`] if the index does not match `db`; [`PlaceError::Dimension`] /
    /// [`PlaceError::BadDescriptor`] for a bad query.
    pub fn query(
        &self,
        db: &DescriptorDatabase,
        query: &[f32],
        opts: &QueryOptions,
    ) -> Result<Vec<Match>, PlaceError> {
        Ok(self
            .query_batch(db, query, opts)?
            .into_iter()
            .next()
            .unwrap_or_default())
    }

    /// Top-`opts.k` for each row of `queries` (row-major), scanning the codes once for all.
    ///
    /// # Errors
    /// As [`Self::query`].
    pub fn query_batch(
        &self,
        db: &DescriptorDatabase,
        queries: &[f32],
        opts: &QueryOptions,
    ) -> Result<Vec<Vec<Match>>, PlaceError> {
        self.check(db)?;
        let d = self.dim;
        if !queries.len().is_multiple_of(d) {
            return Err(PlaceError::Dimension {
                expected: d,
                found: queries.len(),
            });
        }
        let mut q = queries.to_vec();
        for (i, row) in q.chunks_exact_mut(d).enumerate() {
            if !l2_normalize(row) {
                return Err(PlaceError::BadDescriptor {
                    label: i as u64,
                    message: "zero or non-finite query".into(),
                });
            }
        }
        let weights: Vec<Vec<i16>> = q.chunks_exact(d).map(|row| self.weights(row).0).collect();
        let shorts = self.shortlists(db, &weights, opts);
        Ok(q.chunks_exact(d)
            .zip(shorts)
            .map(|(row, s)| Self::rerank(db, row, s, opts))
            .collect())
    }
}

/// `Σ w_j c_j` in `i32`.
#[inline]
fn dot_i16_i8(w: &[i16], c: &[i8]) -> i32 {
    let mut acc = [0i32; 16];
    let cw = w.chunks_exact(16);
    let cc = c.chunks_exact(16);
    let (rw, rc) = (cw.remainder(), cc.remainder());
    for (a, b) in cw.zip(cc) {
        for l in 0..16 {
            acc[l] += i32::from(a[l]) * i32::from(b[l]);
        }
    }
    let mut s: i32 = acc.iter().sum();
    for (a, b) in rw.iter().zip(rc) {
        s += i32::from(*a) * i32::from(*b);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integer_dot_matches_float() {
        let w: Vec<i16> = (0..37).map(|i| (i * 911 % 2001) as i16 - 1000).collect();
        let c: Vec<i8> = (0..37).map(|i| (i * 37 % 255) as i16 as i8).collect();
        let expect: i64 = w
            .iter()
            .zip(&c)
            .map(|(&a, &b)| i64::from(a) * i64::from(b))
            .sum();
        assert_eq!(i64::from(dot_i16_i8(&w, &c)), expect);
    }
}
