//! A row-major batch of equal-length `f32` vectors: embeddings going into a place classifier and
//! the class distributions `P(y | x)` coming out of it.

use super::ContinualError;

/// `rows x dim` row-major `f32` matrix; row `i` is one sample (an embedding or a distribution).
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    dim: usize,
    data: Vec<f32>,
}

impl Batch {
    /// A batch from row-major data.
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if `dim == 0` or `data.len()` is not a multiple of `dim`.
    pub fn new(dim: usize, data: Vec<f32>) -> Result<Self, ContinualError> {
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(ContinualError::Shape(format!(
                "{} values do not form rows of dimension {dim}",
                data.len()
            )));
        }
        Ok(Self { dim, data })
    }

    /// An empty batch of rows of dimension `dim` (at least 1).
    pub fn empty(dim: usize) -> Self {
        Self {
            dim: dim.max(1),
            data: Vec::new(),
        }
    }

    /// A batch built from rows.
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if a row's length differs from `dim` or `dim == 0`.
    pub fn from_rows<R: AsRef<[f32]>>(dim: usize, rows: &[R]) -> Result<Self, ContinualError> {
        let mut b = Self::new(dim, Vec::with_capacity(rows.len() * dim))?;
        for r in rows {
            b.push(r.as_ref())?;
        }
        Ok(b)
    }

    /// Row dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.data.len() / self.dim
    }

    /// `true` if there are no rows.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Row `i`.
    ///
    /// # Panics
    /// If `i >= self.rows()` (an indexing bug, never user input).
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    /// Iterator over the rows.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = &[f32]> + '_ {
        self.data.chunks_exact(self.dim)
    }

    /// The row-major values.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// Consumes the batch into its row-major values.
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// Appends a row.
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if `row.len() != self.dim()`.
    pub fn push(&mut self, row: &[f32]) -> Result<(), ContinualError> {
        if row.len() != self.dim {
            return Err(ContinualError::Shape(format!(
                "row of length {} pushed into a batch of dimension {}",
                row.len(),
                self.dim
            )));
        }
        self.data.extend_from_slice(row);
        Ok(())
    }

    /// Appends all rows of `other`.
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if the dimensions differ.
    pub fn extend(&mut self, other: &Batch) -> Result<(), ContinualError> {
        if other.dim != self.dim {
            return Err(ContinualError::Shape(format!(
                "cannot append rows of dimension {} to a batch of dimension {}",
                other.dim, self.dim
            )));
        }
        self.data.extend_from_slice(&other.data);
        Ok(())
    }

    /// The rows at `indices`, in that order.
    ///
    /// # Panics
    /// If an index is out of range (an indexing bug, never user input).
    pub fn select(&self, indices: &[usize]) -> Batch {
        let mut data = Vec::with_capacity(indices.len() * self.dim);
        for &i in indices {
            data.extend_from_slice(self.row(i));
        }
        Batch {
            dim: self.dim,
            data,
        }
    }
}

/// Index of the largest value (the first one on ties); `0` for an empty slice. NaN never wins.
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    let mut best_v = f32::NEG_INFINITY;
    for (i, &x) in v.iter().enumerate() {
        if x > best_v {
            best = i;
            best_v = x;
        }
    }
    best
}
