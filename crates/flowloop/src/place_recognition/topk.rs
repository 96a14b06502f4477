//! Bounded top-k selection with the crate's deterministic order: score descending, then id
//! ascending.

use std::cmp::Ordering;

/// One retrieval result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    /// Entry id in the database (insertion order, 0-based).
    pub id: usize,
    /// Cosine similarity of the query and the entry.
    pub score: f32,
}

/// `Less` when `a` ranks before `b` (higher score, then lower id).
pub(crate) fn rank(a: &Match, b: &Match) -> Ordering {
    b.score.total_cmp(&a.score).then(a.id.cmp(&b.id))
}

/// The `k` best matches seen so far, kept sorted by [`rank`].
#[derive(Clone, Debug)]
pub(crate) struct TopK {
    k: usize,
    items: Vec<Match>,
}

impl TopK {
    pub(crate) fn new(k: usize) -> Self {
        Self {
            k,
            items: Vec::with_capacity(k + 1),
        }
    }

    /// Offers a candidate.
    #[inline]
    pub(crate) fn push(&mut self, id: usize, score: f32) {
        if self.k == 0 {
            return;
        }
        let m = Match { id, score };
        if self.items.len() == self.k {
            // Full: the candidate must beat the current worst.
            let Some(worst) = self.items.last() else {
                return;
            };
            if rank(&m, worst) != Ordering::Less {
                return;
            }
            self.items.pop();
        }
        let pos = self
            .items
            .partition_point(|x| rank(x, &m) == Ordering::Less);
        self.items.insert(pos, m);
    }

    /// Score a candidate must exceed to enter (`-inf` while not full).
    #[inline]
    pub(crate) fn threshold(&self) -> f32 {
        if self.items.len() < self.k {
            f32::NEG_INFINITY
        } else {
            self.items.last().map_or(f32::NEG_INFINITY, |m| m.score)
        }
    }

    pub(crate) fn merge(&mut self, other: TopK) {
        for m in other.items {
            self.push(m.id, m.score);
        }
    }

    pub(crate) fn into_sorted(self) -> Vec<Match> {
        self.items
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_best_in_deterministic_order() {
        let mut t = TopK::new(3);
        for (id, s) in [(5, 0.5), (1, 0.9), (2, 0.5), (3, 0.1), (4, 0.9), (0, 0.5)] {
            t.push(id, s);
        }
        let ids: Vec<usize> = t.into_sorted().iter().map(|m| m.id).collect();
        assert_eq!(ids, vec![1, 4, 0]);
    }

    #[test]
    fn merge_equals_single_pass() {
        let scores: Vec<f32> = (0..100).map(|i| ((i * 37) % 17) as f32 / 17.0).collect();
        let mut all = TopK::new(7);
        let mut a = TopK::new(7);
        let mut b = TopK::new(7);
        for (i, &s) in scores.iter().enumerate() {
            all.push(i, s);
            if i % 2 == 0 {
                a.push(i, s);
            } else {
                b.push(i, s);
            }
        }
        a.merge(b);
        assert_eq!(a.into_sorted(), all.into_sorted());
    }
}
