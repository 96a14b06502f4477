//! Black-box place models: the only thing a student may do with another robot's model is ask it
//! `x -> P(y | x)` (paper C eq. 1).
//!
//! [`BlackBox`] has exactly one method, [`BlackBox::query`], and no supertrait beyond
//! `Send + Sync`: a function that receives `&dyn BlackBox` cannot read weights, architecture or
//! training data, cannot downcast to the concrete type (the trait does not extend
//! [`std::any::Any`]), and gets back owned probability rows that share nothing with the model.
//! Everything the student learns from a teacher therefore passes through query answers, and
//! [`QueryLog`] counts them: answered queries, and the pseudo samples finally kept (the
//! knowledge-transfer cost of paper C section 3, which charges the samples the teacher sends back
//! and treats the query programs as free).
//!
//! ```compile_fail
//! use flowloop_continual::BlackBox;
//! fn steal(teacher: &dyn BlackBox) {
//!     // A black box offers no parameters, no layers, no training set:
//!     let _ = teacher.parameters();
//! }
//! ```
//!
//! ```compile_fail
//! use flowloop_continual::BlackBox;
//! fn downcast(teacher: &dyn BlackBox) {
//!     // Nor can it be turned back into the concrete model:
//!     let any: &dyn std::any::Any = teacher;
//! }
//! ```

use super::{Batch, ContinualError};
use std::sync::atomic::{AtomicUsize, Ordering};

/// A place classifier seen from outside: it answers queries and nothing else.
pub trait BlackBox: Send + Sync {
    /// Answers a batch of queries: row `i` of the result is the distribution `P(y | x_i)` over the
    /// model's place classes (non-negative, summing to 1).
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if the inputs have the wrong dimension for this model (or any
    /// error of a remote model's transport).
    fn query(&self, inputs: &Batch) -> Result<Batch, ContinualError>;
}

/// A black box made from a closure: a "model" with no parameters at all (tests, stand-ins for
/// remote robots).
pub struct FnBlackBox<F>(F);

impl<F> FnBlackBox<F>
where
    F: Fn(&[f32]) -> Vec<f32> + Send + Sync,
{
    /// Wraps `f`, which maps one input row to one distribution.
    pub fn new(f: F) -> Self {
        Self(f)
    }
}

impl<F> BlackBox for FnBlackBox<F>
where
    F: Fn(&[f32]) -> Vec<f32> + Send + Sync,
{
    fn query(&self, inputs: &Batch) -> Result<Batch, ContinualError> {
        let mut out: Option<Batch> = None;
        for x in inputs.iter() {
            let p = (self.0)(x);
            match &mut out {
                Some(b) => b.push(&p)?,
                None => out = Some(Batch::new(p.len(), p)?),
            }
        }
        Ok(out.unwrap_or_else(|| Batch::empty(1)))
    }
}

/// Wraps a black box and counts what crosses the channel: query rows answered, and pseudo samples
/// the student keeps ([`QueryLog::record_transfer`]).
pub struct QueryLog<'a> {
    inner: &'a dyn BlackBox,
    queries: AtomicUsize,
    transferred: AtomicUsize,
}

impl<'a> QueryLog<'a> {
    /// Starts counting queries to `inner`.
    pub fn new(inner: &'a dyn BlackBox) -> Self {
        Self {
            inner,
            queries: AtomicUsize::new(0),
            transferred: AtomicUsize::new(0),
        }
    }

    /// Query rows answered so far.
    pub fn queries(&self) -> usize {
        self.queries.load(Ordering::Relaxed)
    }

    /// Pseudo samples recorded as sent by the model (the knowledge-transfer cost).
    pub fn transferred(&self) -> usize {
        self.transferred.load(Ordering::Relaxed)
    }

    /// Records `n` pseudo samples `(x, P(y|x))` as sent from the model to the student.
    pub fn record_transfer(&self, n: usize) {
        self.transferred.fetch_add(n, Ordering::Relaxed);
    }
}

impl BlackBox for QueryLog<'_> {
    fn query(&self, inputs: &Batch) -> Result<Batch, ContinualError> {
        self.queries.fetch_add(inputs.rows(), Ordering::Relaxed);
        self.inner.query(inputs)
    }
}
