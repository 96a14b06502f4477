//! The descriptor database: L2-normalised global descriptors with metadata, exact top-k cosine
//! retrieval, temporal exclusion, spatial gating and a binary file format.
//!
//! # Retrieval
//!
//! Descriptors are stored as one row-major `n x d` `f32` matrix of unit rows, so the cosine of a
//! unit query `q` with entry `i` is the dot product `D_i · q`. A single query is a matrix-vector
//! product split over rayon threads; [`DescriptorDatabase::query_batch`] answers `m` queries with
//! a blocked matrix product `D_block · Q^T` (faer's matmul on blocks of [`BATCH_BLOCK_ROWS`] rows),
//! so each block of the database is read from memory once for all queries. Exact search reads
//! `4 n d` bytes per pass; for large databases see [`super::CompressedIndex`].
//!
//! Results are ordered by score (descending), then id (ascending), whatever the thread count.
//!
//! # Filters
//!
//! - *Temporal exclusion*: entries whose timestamp lies within `window_s` of the query time are
//!   skipped (a keyframe always looks like its recent neighbours; those are not loops).
//! - *Spatial gating*: when entries carry an odometry position, only entries within `radius` of
//!   a given centre are scored. The gate is a linear scan of the positions (3 subtractions per
//!   entry, about 10 us for 10,000 keyframes), exact in `f64`, and cheap next to the descriptor
//!   scores of the entries it admits; a position update (after a pose-graph correction) costs
//!   nothing.
//!
//! # File format (`.fvdb`, little-endian)
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 8 | magic `FLVPRDB1` |
//! | 8 | 4 | `u32` dimension `d` |
//! | 12 | 8 | `u64` entry count `n` |
//! | 20 | 40 n | per entry: `u64` label, `f64` timestamp, 3 `f64` position (all NaN when absent) |
//! | 20 + 40 n | 4 n d | descriptors, row-major `f32` |
//!
//! A reader error names the file and the byte offset of the bad field.

use super::PlaceError;
use super::topk::{Match, TopK, rank};
use crate::formats::FormatError;
use rayon::prelude::*;
use std::path::Path;

/// Rows per block of the batched product (4 MiB of `f32` at d = 2304... times 0.5).
pub const BATCH_BLOCK_ROWS: usize = 512;

/// Rows per rayon task for single queries.
const ROW_CHUNK: usize = 2048;

const MAGIC: &[u8; 8] = b"FLVPRDB1";
const HEADER_BYTES: usize = 20;
const ENTRY_BYTES: usize = 40;

/// Metadata of one database entry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EntryMeta {
    /// Caller's label (frame index, file number).
    pub label: u64,
    /// Time stamp, seconds (used by the temporal exclusion window).
    pub timestamp: f64,
    /// Position (e.g. the odometry estimate of `world_from_cam`'s translation), if known.
    pub position: Option<[f64; 3]>,
}

/// Excludes entries recorded within `window_s` seconds of `query_time`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TemporalWindow {
    /// Time of the query, seconds.
    pub query_time: f64,
    /// Half-width of the excluded window, seconds.
    pub window_s: f64,
}

/// Keeps only entries whose position is within `radius` of `center`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpatialGate {
    /// Centre of the search ball.
    pub center: [f64; 3],
    /// Radius, in the positions' unit.
    pub radius: f64,
}

/// Options of a query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QueryOptions {
    /// Number of results.
    pub k: usize,
    /// Temporal exclusion window.
    pub temporal: Option<TemporalWindow>,
    /// Spatial gate (entries without a position are then skipped).
    pub spatial: Option<SpatialGate>,
    /// Results below this cosine are dropped.
    pub min_score: f32,
    /// Only entries with an id below this (e.g. to skip the most recent keyframes).
    pub before_id: Option<usize>,
}

impl QueryOptions {
    /// The `k` best matches, no filters.
    pub fn top(k: usize) -> Self {
        Self {
            k,
            temporal: None,
            spatial: None,
            min_score: f32::NEG_INFINITY,
            before_id: None,
        }
    }

    fn has_row_filter(&self) -> bool {
        self.temporal.is_some() || self.before_id.is_some()
    }
}

/// L2-normalises `v` in place; returns false if it is zero or not finite.
pub fn l2_normalize(v: &mut [f32]) -> bool {
    let n2: f64 = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
    if !(n2.is_finite() && n2 > 0.0) {
        return false;
    }
    let inv = (1.0 / n2.sqrt()) as f32;
    v.iter_mut().for_each(|x| *x *= inv);
    true
}

/// Dot product of two equal-length slices (auto-vectorised, 8 partial sums).
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// A database of unit-norm global descriptors (see the [module docs](self)).
#[derive(Clone)]
pub struct DescriptorDatabase {
    dim: usize,
    data: Vec<f32>,
    meta: Vec<EntryMeta>,
}

impl std::fmt::Debug for DescriptorDatabase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DescriptorDatabase")
            .field("dim", &self.dim)
            .field("len", &self.meta.len())
            .finish()
    }
}

impl DescriptorDatabase {
    /// An empty database of `dim`-dimensional descriptors.
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            data: Vec::new(),
            meta: Vec::new(),
        }
    }

    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.meta.len()
    }

    /// True if empty.
    pub fn is_empty(&self) -> bool {
        self.meta.is_empty()
    }

    /// Metadata of entry `id`.
    pub fn meta(&self, id: usize) -> Option<&EntryMeta> {
        self.meta.get(id)
    }

    /// The stored (unit) descriptor of entry `id`.
    pub fn descriptor(&self, id: usize) -> Option<&[f32]> {
        (id < self.len()).then(|| &self.data[id * self.dim..(id + 1) * self.dim])
    }

    /// All descriptors, row-major `len x dim`.
    pub fn matrix(&self) -> &[f32] {
        &self.data
    }

    /// Bytes held by the descriptors and metadata.
    pub fn memory_bytes(&self) -> usize {
        self.data.len() * 4 + self.meta.len() * std::mem::size_of::<EntryMeta>()
    }

    fn check(&self, d: &[f32]) -> Result<(), PlaceError> {
        if d.len() != self.dim {
            return Err(PlaceError::Dimension {
                expected: self.dim,
                found: d.len(),
            });
        }
        Ok(())
    }

    /// Adds a descriptor (normalised here) and returns its id.
    ///
    /// # Errors
    /// [`PlaceError::Dimension`] on a wrong length, [`PlaceError::BadDescriptor`] if it is zero
    /// or not finite.
    pub fn add(&mut self, descriptor: &[f32], meta: EntryMeta) -> Result<usize, PlaceError> {
        self.check(descriptor)?;
        let mut v = descriptor.to_vec();
        if !l2_normalize(&mut v) {
            return Err(PlaceError::BadDescriptor {
                label: meta.label,
                message: "zero or non-finite descriptor".into(),
            });
        }
        let id = self.meta.len();
        self.data.extend_from_slice(&v);
        self.meta.push(meta);
        Ok(id)
    }

    /// Updates the position of entry `id` (after a pose-graph correction). Unknown ids are
    /// ignored.
    pub fn set_position(&mut self, id: usize, position: [f64; 3]) {
        if let Some(m) = self.meta.get_mut(id) {
            m.position = Some(position);
        }
    }

    pub(crate) fn admits(&self, id: usize, opts: &QueryOptions) -> bool {
        if opts.before_id.is_some_and(|b| id >= b) {
            return false;
        }
        let m = &self.meta[id];
        if let Some(t) = opts.temporal
            && (m.timestamp - t.query_time).abs() < t.window_s
        {
            return false;
        }
        if let Some(g) = opts.spatial {
            let Some(p) = m.position else {
                return false;
            };
            let d2: f64 = (0..3).map(|i| (p[i] - g.center[i]).powi(2)).sum();
            // A non-finite position (or centre) is never inside the gate.
            if d2.is_nan() || d2 > g.radius * g.radius {
                return false;
            }
        }
        true
    }

    /// Ids that pass the spatial gate (and the other filters), sorted; `None` when there is no
    /// gate.
    fn gated_ids(&self, opts: &QueryOptions) -> Option<Vec<usize>> {
        opts.spatial?;
        Some(
            (0..self.meta.len())
                .filter(|&i| self.admits(i, opts))
                .collect(),
        )
    }

    /// The `opts.k` entries most similar to `query` (normalised here), best first.
    ///
    /// # Errors
    /// [`PlaceError::Dimension`] / [`PlaceError::BadDescriptor`] for a bad query.
    pub fn query(&self, query: &[f32], opts: &QueryOptions) -> Result<Vec<Match>, PlaceError> {
        self.check(query)?;
        let mut q = query.to_vec();
        if !l2_normalize(&mut q) {
            return Err(PlaceError::BadDescriptor {
                label: 0,
                message: "zero or non-finite query".into(),
            });
        }
        Ok(self.query_unit(&q, opts))
    }

    /// [`Self::query`] for an already normalised query of the right length.
    pub(crate) fn query_unit(&self, q: &[f32], opts: &QueryOptions) -> Vec<Match> {
        let d = self.dim;
        let top = if let Some(ids) = self.gated_ids(opts) {
            let mut t = TopK::new(opts.k);
            for id in ids {
                t.push(id, dot(&self.data[id * d..(id + 1) * d], q));
            }
            t
        } else {
            let filtered = opts.has_row_filter();
            self.data
                .par_chunks(ROW_CHUNK * d.max(1))
                .enumerate()
                .map(|(c, rows)| {
                    let mut t = TopK::new(opts.k);
                    for (r, row) in rows.chunks_exact(d.max(1)).enumerate() {
                        let id = c * ROW_CHUNK + r;
                        if filtered && !self.admits(id, opts) {
                            continue;
                        }
                        t.push(id, dot(row, q));
                    }
                    t
                })
                .reduce(
                    || TopK::new(opts.k),
                    |mut a, b| {
                        a.merge(b);
                        a
                    },
                )
        };
        top.into_sorted()
            .into_iter()
            .filter(|m| m.score >= opts.min_score)
            .collect()
    }

    /// Answers `queries.len() / dim` queries (row-major, normalised here) with one blocked
    /// matrix product over the database; the same options apply to each (a temporal window is
    /// usually per query: use [`Self::query`] then). Results as in [`Self::query`].
    ///
    /// # Errors
    /// [`PlaceError::Dimension`] if `queries.len()` is not a multiple of the dimension, or
    /// [`PlaceError::BadDescriptor`] for a zero query.
    pub fn query_batch(
        &self,
        queries: &[f32],
        opts: &QueryOptions,
    ) -> Result<Vec<Vec<Match>>, PlaceError> {
        let d = self.dim;
        if d == 0 || !queries.len().is_multiple_of(d) {
            return Err(PlaceError::Dimension {
                expected: d,
                found: queries.len(),
            });
        }
        let m = queries.len() / d;
        let mut q = queries.to_vec();
        for (i, row) in q.chunks_exact_mut(d).enumerate() {
            if !l2_normalize(row) {
                return Err(PlaceError::BadDescriptor {
                    label: i as u64,
                    message: "zero or non-finite query".into(),
                });
            }
        }
        if opts.spatial.is_some() || m == 0 {
            return Ok(q
                .chunks_exact(d)
                .map(|row| self.query_unit(row, opts))
                .collect());
        }
        let filtered = opts.has_row_filter();
        let q_mat = faer::MatRef::from_row_major_slice(&q, m, d);
        let tops = self
            .data
            .par_chunks(BATCH_BLOCK_ROWS * d)
            .enumerate()
            .fold(
                || vec![TopK::new(opts.k); m],
                |mut tops, (b, rows)| {
                    let nb = rows.len() / d;
                    let block = faer::MatRef::from_row_major_slice(rows, nb, d);
                    // scores (m x nb) = Q · D_block^T
                    let mut scores = faer::Mat::<f32>::zeros(m, nb);
                    faer::linalg::matmul::matmul(
                        scores.as_mut(),
                        faer::Accum::Replace,
                        q_mat,
                        block.transpose(),
                        1.0f32,
                        faer::Par::Seq,
                    );
                    for (qi, top) in tops.iter_mut().enumerate() {
                        for r in 0..nb {
                            let id = b * BATCH_BLOCK_ROWS + r;
                            let s = scores[(qi, r)];
                            if s < top.threshold() || (filtered && !self.admits(id, opts)) {
                                continue;
                            }
                            top.push(id, s);
                        }
                    }
                    tops
                },
            )
            .reduce(
                || vec![TopK::new(opts.k); m],
                |mut a, b| {
                    for (x, y) in a.iter_mut().zip(b) {
                        x.merge(y);
                    }
                    a
                },
            );
        Ok(tops
            .into_iter()
            .map(|t| {
                t.into_sorted()
                    .into_iter()
                    .filter(|mm| mm.score >= opts.min_score)
                    .collect()
            })
            .collect())
    }

    /// Brute-force reference ranking of every entry (for tests and recall measurements).
    pub fn rank_all(&self, query_unit: &[f32]) -> Vec<Match> {
        let d = self.dim;
        let mut v: Vec<Match> = (0..self.len())
            .map(|id| Match {
                id,
                score: dot(&self.data[id * d..(id + 1) * d], query_unit),
            })
            .collect();
        v.sort_by(rank);
        v
    }

    /// Writes the database to `path` in the documented binary format.
    ///
    /// # Errors
    /// [`PlaceError::Format`] if the file cannot be written.
    pub fn save(&self, path: &Path) -> Result<(), PlaceError> {
        let mut buf = Vec::with_capacity(HEADER_BYTES + self.len() * (ENTRY_BYTES + 4 * self.dim));
        buf.extend_from_slice(MAGIC);
        buf.extend_from_slice(&(self.dim as u32).to_le_bytes());
        buf.extend_from_slice(&(self.len() as u64).to_le_bytes());
        for m in &self.meta {
            buf.extend_from_slice(&m.label.to_le_bytes());
            buf.extend_from_slice(&m.timestamp.to_le_bytes());
            let p = m.position.unwrap_or([f64::NAN; 3]);
            for x in p {
                buf.extend_from_slice(&x.to_le_bytes());
            }
        }
        for x in &self.data {
            buf.extend_from_slice(&x.to_le_bytes());
        }
        crate::formats::create_parent_dirs(path)?;
        std::fs::write(path, buf).map_err(|e| FormatError::io(path, e))?;
        Ok(())
    }

    /// Reads a database written by [`Self::save`].
    ///
    /// # Errors
    /// [`PlaceError::Format`] if the file cannot be read; [`PlaceError::Corrupt`] with the byte
    /// offset for a bad magic, a truncated file, trailing bytes, or a descriptor that is not
    /// finite and unit-norm.
    pub fn load(path: &Path) -> Result<Self, PlaceError> {
        let bytes = std::fs::read(path).map_err(|e| FormatError::io(path, e))?;
        let corrupt = |offset: usize, message: String| PlaceError::Corrupt {
            path: path.to_path_buf(),
            offset: offset as u64,
            message,
        };
        if bytes.len() < HEADER_BYTES {
            return Err(corrupt(
                bytes.len(),
                format!("truncated header ({} of {HEADER_BYTES} bytes)", bytes.len()),
            ));
        }
        if &bytes[..8] != MAGIC {
            return Err(corrupt(
                0,
                "bad magic (not a flowloop descriptor database)".into(),
            ));
        }
        let u32_at =
            |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
        let u64_at = |o: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&bytes[o..o + 8]);
            u64::from_le_bytes(a)
        };
        let dim = u32_at(8) as usize;
        let n64 = u64_at(12);
        if dim == 0 {
            return Err(corrupt(8, "dimension 0".into()));
        }
        let row_bytes = ENTRY_BYTES as u64 + 4 * dim as u64;
        let expected = n64
            .checked_mul(row_bytes)
            .and_then(|b| b.checked_add(HEADER_BYTES as u64));
        let Some(expected) = expected else {
            return Err(corrupt(12, format!("entry count {n64} overflows")));
        };
        if (bytes.len() as u64) < expected {
            return Err(corrupt(
                bytes.len(),
                format!(
                    "truncated: {n64} entries of dimension {dim} need {expected} bytes, file has {}",
                    bytes.len()
                ),
            ));
        }
        if (bytes.len() as u64) > expected {
            return Err(corrupt(
                expected as usize,
                format!("{} trailing bytes", bytes.len() as u64 - expected),
            ));
        }
        let n = n64 as usize;
        let f64_at = |o: usize| f64::from_bits(u64_at(o));
        let mut db = Self::new(dim);
        db.meta.reserve(n);
        for i in 0..n {
            let o = HEADER_BYTES + i * ENTRY_BYTES;
            let label = u64_at(o);
            let timestamp = f64_at(o + 8);
            if !timestamp.is_finite() {
                return Err(corrupt(o + 8, format!("entry {i}: non-finite timestamp")));
            }
            let p = [f64_at(o + 16), f64_at(o + 24), f64_at(o + 32)];
            let position = if p.iter().all(|x| x.is_nan()) {
                None
            } else if p.iter().all(|x| x.is_finite()) {
                Some(p)
            } else {
                return Err(corrupt(o + 16, format!("entry {i}: non-finite position")));
            };
            db.meta.push(EntryMeta {
                label,
                timestamp,
                position,
            });
        }
        let base = HEADER_BYTES + n * ENTRY_BYTES;
        db.data = bytes[base..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        for i in 0..n {
            let row = &db.data[i * dim..(i + 1) * dim];
            let n2: f64 = row.iter().map(|&x| f64::from(x).powi(2)).sum();
            if !(n2.is_finite() && (n2 - 1.0).abs() < 1e-3) {
                return Err(corrupt(
                    base + i * dim * 4,
                    format!("descriptor {i} is not a finite unit vector (squared norm {n2})"),
                ));
            }
        }
        Ok(db)
    }
}
