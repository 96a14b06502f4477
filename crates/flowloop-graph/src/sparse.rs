//! Block-sparse symmetric matrices (lower triangle, CSC) and faer's sparse Cholesky with the
//! symbolic analysis (AMD ordering, elimination tree, supernodes) done once per pattern and the
//! numeric factorisation re-run on new values.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::perm::PermRef;
use faer::sparse::linalg::amd;
use faer::sparse::linalg::cholesky::{
    LltRef, SymbolicCholesky, SymmetricOrdering, factorize_symbolic_cholesky,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};

/// Parallelism of the numeric factorisation and solves: rayon on all of its threads.
fn par() -> Par {
    Par::rayon(0)
}

/// Lower-triangular CSC pattern of a symmetric matrix made of `bs x bs` blocks.
///
/// Column `b·bs + k` stores, in order: the diagonal block's rows `k..bs`, then the full
/// `bs` rows of every neighbour block `a > b` in increasing `a`.
#[derive(Clone, Debug)]
pub(crate) struct BlockPattern {
    pub bs: usize,
    pub nblocks: usize,
    pub col_ptr: Vec<usize>,
    pub row_idx: Vec<usize>,
    /// Sorted neighbours `a > b` of each block column `b`.
    nbrs: Vec<Vec<usize>>,
}

/// Where the `(a, b)` block (`a > b`) lives: block column `b`, neighbour slot `slot`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct OffDiagSlot {
    pub col_block: usize,
    pub slot: usize,
}

impl BlockPattern {
    /// The pattern with every diagonal block and the blocks of `pairs` (unordered, any repeats).
    pub fn new(nblocks: usize, bs: usize, pairs: impl Iterator<Item = (usize, usize)>) -> Self {
        let mut nbrs: Vec<Vec<usize>> = vec![Vec::new(); nblocks];
        for (a, b) in pairs {
            if a == b {
                continue;
            }
            let (hi, lo) = if a > b { (a, b) } else { (b, a) };
            nbrs[lo].push(hi);
        }
        for v in &mut nbrs {
            v.sort_unstable();
            v.dedup();
        }
        let n = nblocks * bs;
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::new();
        col_ptr.push(0);
        for (b, nb) in nbrs.iter().enumerate() {
            for k in 0..bs {
                for r in k..bs {
                    row_idx.push(b * bs + r);
                }
                for &a in nb {
                    for r in 0..bs {
                        row_idx.push(a * bs + r);
                    }
                }
                col_ptr.push(row_idx.len());
            }
        }
        Self {
            bs,
            nblocks,
            col_ptr,
            row_idx,
            nbrs,
        }
    }

    /// Fill-reducing ordering: AMD on the block graph, expanded to scalars (blocks stay
    /// contiguous, which suits the supernodal factorisation). Returns `(forward, inverse)`.
    pub fn block_amd(&self) -> Option<(Vec<usize>, Vec<usize>)> {
        let nb = self.nblocks;
        let mut cp = Vec::with_capacity(nb + 1);
        let mut ri = Vec::new();
        cp.push(0);
        for (b, nbr) in self.nbrs.iter().enumerate() {
            ri.push(b);
            ri.extend_from_slice(nbr);
            cp.push(ri.len());
        }
        let sym = SymbolicSparseColMatRef::new_checked(nb, nb, &cp, None, &ri);
        let mut fwd = vec![0usize; nb];
        let mut inv = vec![0usize; nb];
        let mut buf = MemBuffer::try_new(amd::order_scratch::<usize>(nb, ri.len())).ok()?;
        amd::order(
            &mut fwd,
            &mut inv,
            sym,
            Default::default(),
            MemStack::new(&mut buf),
        )
        .ok()?;
        let bs = self.bs;
        let mut f = Vec::with_capacity(nb * bs);
        let mut i = Vec::with_capacity(nb * bs);
        for b in 0..nb {
            for k in 0..bs {
                f.push(fwd[b] * bs + k);
                i.push(inv[b] * bs + k);
            }
        }
        Some((f, i))
    }

    /// Matrix dimension.
    pub fn dim(&self) -> usize {
        self.nblocks * self.bs
    }

    /// Number of stored values.
    pub fn nnz(&self) -> usize {
        self.row_idx.len()
    }

    /// The slot of block `(a, b)`, `a != b`, which must be in the pattern.
    pub fn slot(&self, a: usize, b: usize) -> Option<OffDiagSlot> {
        let (hi, lo) = if a > b { (a, b) } else { (b, a) };
        let s = self.nbrs[lo].binary_search(&hi).ok()?;
        Some(OffDiagSlot {
            col_block: lo,
            slot: s,
        })
    }

    /// Position of the diagonal entry of scalar column `c`.
    pub fn diag_pos(&self, c: usize) -> usize {
        self.col_ptr[c]
    }

    /// Adds the lower triangle of the symmetric diagonal block `m` (`bs x bs`, column-major
    /// accessor) at block `b`.
    pub fn add_diag(&self, values: &mut [f64], b: usize, m: impl Fn(usize, usize) -> f64) {
        let bs = self.bs;
        for k in 0..bs {
            let base = self.col_ptr[b * bs + k];
            for r in k..bs {
                values[base + r - k] += m(r, k);
            }
        }
    }

    /// Adds block `m` at the slot of `(hi, lo)`, `m(r, k)` being the entry in row `hi·bs + r`,
    /// column `lo·bs + k`.
    pub fn add_offdiag(&self, values: &mut [f64], s: OffDiagSlot, m: impl Fn(usize, usize) -> f64) {
        let bs = self.bs;
        for k in 0..bs {
            let base = self.col_ptr[s.col_block * bs + k] + (bs - k) + s.slot * bs;
            for r in 0..bs {
                values[base + r] += m(r, k);
            }
        }
    }

    /// `y = A x` for the symmetric matrix with these lower-triangle values.
    pub fn sym_mul(&self, values: &[f64], x: &[f64], y: &mut [f64]) {
        y.iter_mut().for_each(|v| *v = 0.0);
        for c in 0..self.dim() {
            let range = self.col_ptr[c]..self.col_ptr[c + 1];
            for (&r, &v) in self.row_idx[range.clone()].iter().zip(&values[range]) {
                y[r] += v * x[c];
                if r != c {
                    y[c] += v * x[r];
                }
            }
        }
    }
}

/// A sparse Cholesky factorisation whose symbolic part is computed once.
pub(crate) struct SparseCholesky {
    symbolic: SymbolicCholesky<usize>,
    l_values: Vec<f64>,
    factor_buf: MemBuffer,
    solve_buf: MemBuffer,
    factored: bool,
}

/// The numeric factorisation met a non-positive pivot.
#[derive(Debug, Clone, Copy)]
pub(crate) struct NotPositiveDefinite;

impl SparseCholesky {
    /// Symbolic analysis of the pattern.
    pub fn new(p: &BlockPattern) -> Result<Self, String> {
        let n = p.dim();
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &p.col_ptr, None, &p.row_idx);
        let symbolic = match p.block_amd() {
            Some((fwd, inv)) => factorize_symbolic_cholesky(
                sym,
                Side::Lower,
                SymmetricOrdering::Custom(PermRef::new_checked(&fwd, &inv, n)),
                Default::default(),
            ),
            None => factorize_symbolic_cholesky(
                sym,
                Side::Lower,
                SymmetricOrdering::Amd,
                Default::default(),
            ),
        }
        .map_err(|e| format!("symbolic Cholesky failed: {e:?}"))?;
        let par = par();
        let factor_buf = MemBuffer::try_new(
            symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default()),
        )
        .map_err(|_| "out of memory for the Cholesky workspace".to_string())?;
        let solve_buf = MemBuffer::try_new(symbolic.solve_in_place_scratch::<f64>(1, par))
            .map_err(|_| "out of memory for the Cholesky workspace".to_string())?;
        let l_values = vec![0.0; symbolic.len_val()];
        Ok(Self {
            symbolic,
            l_values,
            factor_buf,
            solve_buf,
            factored: false,
        })
    }

    /// Entries of the factor `L` (fill-in measure).
    pub fn factor_nnz(&self) -> usize {
        self.symbolic.len_val()
    }

    /// Numeric factorisation of the matrix with pattern `p` and lower-triangle `values`.
    pub fn factorize(
        &mut self,
        p: &BlockPattern,
        values: &[f64],
    ) -> Result<(), NotPositiveDefinite> {
        let n = p.dim();
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &p.col_ptr, None, &p.row_idx);
        let a = SparseColMatRef::new(sym, values);
        self.factored = false;
        self.symbolic
            .factorize_numeric_llt::<f64>(
                &mut self.l_values,
                a,
                Side::Lower,
                LltRegularization::default(),
                par(),
                MemStack::new(&mut self.factor_buf),
                Default::default(),
            )
            .map_err(|_| NotPositiveDefinite)?;
        self.factored = true;
        Ok(())
    }

    /// Solves `A x = rhs` in place with the last factorisation.
    pub fn solve_in_place(&mut self, rhs: &mut [f64]) {
        if !self.factored {
            return;
        }
        let n = rhs.len();
        let llt = LltRef::<usize, f64>::new(&self.symbolic, &self.l_values);
        llt.solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(rhs, n, 1),
            par(),
            MemStack::new(&mut self.solve_buf),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_pattern_solve_matches_dense() {
        // A 4-block chain plus one loop, block size 2, made diagonally dominant.
        let pairs = [(0, 1), (1, 2), (2, 3), (3, 0)];
        let p = BlockPattern::new(4, 2, pairs.iter().copied());
        let mut vals = vec![0.0; p.nnz()];
        let mut dense = nalgebra::DMatrix::<f64>::zeros(8, 8);
        for b in 0..4 {
            p.add_diag(&mut vals, b, |r, k| if r == k { 10.0 } else { 0.5 });
            for r in 0..2 {
                for k in 0..2 {
                    dense[(2 * b + r, 2 * b + k)] += if r == k { 10.0 } else { 0.5 };
                }
            }
        }
        for &(a, b) in &pairs {
            let (hi, lo) = if a > b { (a, b) } else { (b, a) };
            let s = p.slot(hi, lo).unwrap_or_else(|| panic!("slot {hi},{lo}"));
            p.add_offdiag(&mut vals, s, |r, k| 1.0 + r as f64 - 0.3 * k as f64);
            for r in 0..2 {
                for k in 0..2 {
                    let v = 1.0 + r as f64 - 0.3 * k as f64;
                    dense[(2 * hi + r, 2 * lo + k)] += v;
                    dense[(2 * lo + k, 2 * hi + r)] += v;
                }
            }
        }
        let mut chol = SparseCholesky::new(&p).unwrap_or_else(|e| panic!("{e}"));
        chol.factorize(&p, &vals)
            .unwrap_or_else(|_| panic!("not PD"));
        let b: Vec<f64> = (0..8).map(|i| i as f64 - 3.0).collect();
        let mut x = b.clone();
        chol.solve_in_place(&mut x);
        let xd = dense
            .clone()
            .cholesky()
            .unwrap_or_else(|| panic!("dense not PD"))
            .solve(&nalgebra::DVector::from_vec(b.clone()));
        for i in 0..8 {
            assert!((x[i] - xd[i]).abs() < 1e-12, "{i}: {} vs {}", x[i], xd[i]);
        }
        let mut y = vec![0.0; 8];
        p.sym_mul(&vals, &x, &mut y);
        for i in 0..8 {
            assert!((y[i] - b[i]).abs() < 1e-10);
        }
    }
}
