//! Retained real training samples, per class: the only training data a robot keeps after
//! training (paper C section 5.1 item 1), used by the Replay, Prior and Mixup strategies.

use super::{Batch, ContinualError};
use rand::Rng;
use rand::seq::SliceRandom;
use std::collections::BTreeMap;

/// Real samples kept per class (rows in insertion order).
#[derive(Clone, Debug, PartialEq)]
pub struct Memory {
    dim: usize,
    per_class: BTreeMap<usize, Batch>,
}

impl Memory {
    /// An empty memory for inputs of dimension `dim`.
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            per_class: BTreeMap::new(),
        }
    }

    /// Keeps at most `per_class` samples of each class of a labelled training set, drawn at random
    /// (seeded by `rng`); everything else is discarded.
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if `labels.len() != x.rows()`.
    pub fn retain<R: Rng + ?Sized>(
        x: &Batch,
        labels: &[usize],
        per_class: usize,
        rng: &mut R,
    ) -> Result<Self, ContinualError> {
        if labels.len() != x.rows() {
            return Err(ContinualError::Shape(format!(
                "{} labels for {} samples",
                labels.len(),
                x.rows()
            )));
        }
        let mut by_class: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for (i, &c) in labels.iter().enumerate() {
            by_class.entry(c).or_default().push(i);
        }
        let mut m = Self::new(x.dim());
        for (c, mut idx) in by_class {
            idx.shuffle(rng);
            idx.truncate(per_class);
            if !idx.is_empty() {
                m.per_class.insert(c, x.select(&idx));
            }
        }
        Ok(m)
    }

    /// The first `per_class` samples of every class (a subset of this memory).
    pub fn truncated(&self, per_class: usize) -> Self {
        let per_class_map = self
            .per_class
            .iter()
            .filter(|_| per_class > 0)
            .map(|(&c, b)| {
                let idx: Vec<usize> = (0..b.rows().min(per_class)).collect();
                (c, b.select(&idx))
            })
            .collect();
        Self {
            dim: self.dim,
            per_class: per_class_map,
        }
    }

    /// Input dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The samples of `class`, if any.
    pub fn get(&self, class: usize) -> Option<&Batch> {
        self.per_class.get(&class)
    }

    /// Classes with at least one sample, ascending.
    pub fn classes(&self) -> Vec<usize> {
        self.per_class.keys().copied().collect()
    }

    /// Total number of samples.
    pub fn len(&self) -> usize {
        self.per_class.values().map(Batch::rows).sum()
    }

    /// `true` if nothing is retained.
    pub fn is_empty(&self) -> bool {
        self.per_class.is_empty()
    }

    /// Adds samples of `class` (after the existing ones).
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if the dimension differs.
    pub fn add(&mut self, class: usize, rows: &Batch) -> Result<(), ContinualError> {
        if rows.is_empty() {
            return Ok(());
        }
        if rows.dim() != self.dim {
            return Err(ContinualError::Shape(format!(
                "memory of dimension {} given rows of dimension {}",
                self.dim,
                rows.dim()
            )));
        }
        match self.per_class.get_mut(&class) {
            Some(b) => b.extend(rows)?,
            None => {
                self.per_class.insert(class, rows.clone());
            }
        }
        Ok(())
    }

    /// All samples as one batch (classes ascending).
    pub fn all(&self) -> Batch {
        let mut b = Batch::empty(self.dim);
        for rows in self.per_class.values() {
            // Same dimension by construction.
            let _ = b.extend(rows);
        }
        b
    }
}
