//! Recall@N of a describer on two aligned image folders (database and queries): query `i` and
//! database image `j` show the same place when `|i - j| <= tolerance` (file order, as in the
//! Nordland fixture where the same file name is the same place). The metric is
//! [`crate::eval::recall_at_n`] with a [`ToleranceWindow`].
//!
//! Recall is also reported over the **distinguishable** queries alone
//! ([`distinguishable_queries`]): those whose database image has no near-duplicate outside the
//! tolerance. Where the vehicle stood still (a station) or saw nothing (a tunnel, a black frame),
//! tens of database images are the same picture, and which of them ranks first is luck. The
//! Nordland fixture's held-out files 0..249 hold 94 such queries (black frames 0-16, a station
//! stop at 128-178, a tunnel at 187-201, a stop at 220-234); benchmarks built on Nordland drop
//! the stops and tunnels for the same reason.

use super::{Describer, DescriptorDatabase, EntryMeta, PlaceError, QueryOptions};
use crate::eval::{MatchOracle, Subset, ToleranceWindow, recall_at_n};
use crate::formats::FormatError;
use crate::input::FrameImage;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Recall at 1, 5 and 10, and the time spent describing.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct RecallReport {
    /// Describer name.
    pub model: String,
    /// Fraction of queries with a correct match at rank 1.
    pub recall_at_1: f64,
    /// ... within the first 5.
    pub recall_at_5: f64,
    /// ... within the first 10.
    pub recall_at_10: f64,
    /// Number of queries.
    pub queries: usize,
    /// Recall at 1, 5 and 10 over the distinguishable queries ([`distinguishable_queries`]);
    /// `None` when there is none.
    pub distinguishable_recall: Option<[f64; 3]>,
    /// Number of distinguishable queries.
    pub distinguishable_queries: usize,
    /// Database size.
    pub database: usize,
    /// Tolerance in files.
    pub tolerance: usize,
    /// Mean wall time per described image, milliseconds.
    pub ms_per_image: f64,
}

/// Image files of `dir` (png, jpg, jpeg, ppm, pgm), sorted by name.
///
/// # Errors
/// [`PlaceError::Format`] if the folder cannot be read or holds no image.
pub fn image_files(dir: &Path) -> Result<Vec<PathBuf>, PlaceError> {
    let rd = std::fs::read_dir(dir).map_err(|e| FormatError::io(dir, e))?;
    let mut files = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| FormatError::io(dir, e))?;
        let p = entry.path();
        let ext = p
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        if matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg" | "ppm" | "pgm")) {
            files.push(p);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(FormatError::file(dir, "no image files (png, jpg, ppm, pgm)").into());
    }
    Ok(files)
}

/// Loads every image of a folder in name order.
///
/// # Errors
/// As [`image_files`], or an image that cannot be decoded (named in the error).
pub fn load_images(dir: &Path) -> Result<Vec<FrameImage>, PlaceError> {
    image_files(dir)?
        .iter()
        .map(|p| FrameImage::open(p).map_err(|e| FormatError::file(p, e.to_string()).into()))
        .collect()
}

/// Gray levels (of 255) below which two images count as the same picture in
/// [`distinguishable_queries`]: sensor noise between frames of a standing train is 0.2-0.6, two
/// neighbouring Nordland files of a moving one differ by 8-95.
pub const DUPLICATE_GRAY_LEVELS: f32 = 2.0;

/// `keep[i]`: whether database image `i` (the true place of query `i`) has no near-duplicate
/// among the database images more than `tolerance` files away. Near-duplicate: a mean absolute
/// difference under `max_difference` gray levels (of 255) between the two images' 64 x 32 gray
/// thumbnails. Quadratic in the database size (250 images: about 0.1 s), for evaluation sets.
pub fn distinguishable_queries(
    database: &[FrameImage],
    tolerance: usize,
    max_difference: f32,
) -> Vec<bool> {
    let thumbs: Vec<Vec<f32>> = database
        .iter()
        .map(|im| super::raw::thumbnail(im, 64, 32))
        .collect();
    let limit = max_difference / 255.0;
    (0..thumbs.len())
        .map(|i| {
            !thumbs.iter().enumerate().any(|(j, t)| {
                i.abs_diff(j) > tolerance && {
                    let sad: f32 = t.iter().zip(&thumbs[i]).map(|(a, b)| (a - b).abs()).sum();
                    sad < limit * t.len() as f32
                }
            })
        })
        .collect()
}

/// Describes both image sets with `describer` and measures recall@{1,5,10}, over all queries and
/// over the [distinguishable](distinguishable_queries) ones.
///
/// # Errors
/// [`PlaceError`] if an image cannot be described or the sets are empty.
pub fn evaluate_recall(
    describer: &dyn Describer,
    database: &[FrameImage],
    queries: &[FrameImage],
    tolerance: usize,
) -> Result<RecallReport, PlaceError> {
    let keep = distinguishable_queries(database, tolerance, DUPLICATE_GRAY_LEVELS);
    evaluate_recall_on(describer, database, queries, tolerance, &keep)
}

/// [`evaluate_recall`] with the distinguishable queries given (`keep`, from
/// [`distinguishable_queries`] on the same database and tolerance), for evaluating several
/// describers on one set without recomputing them.
///
/// # Errors
/// As [`evaluate_recall`].
pub fn evaluate_recall_on(
    describer: &dyn Describer,
    database: &[FrameImage],
    queries: &[FrameImage],
    tolerance: usize,
    keep: &[bool],
) -> Result<RecallReport, PlaceError> {
    if database.is_empty() || queries.is_empty() {
        return Err(PlaceError::Params("empty database or query set".into()));
    }
    let t0 = Instant::now();
    let db_desc = describer.describe_batch(database)?;
    let q_desc = describer.describe_batch(queries)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3 / (database.len() + queries.len()) as f64;
    let mut db = DescriptorDatabase::new(describer.dim());
    for (i, d) in db_desc.iter().enumerate() {
        db.add(
            d,
            EntryMeta {
                label: i as u64,
                timestamp: i as f64,
                position: None,
            },
        )?;
    }
    let flat: Vec<f32> = q_desc.concat();
    let results = db.query_batch(&flat, &QueryOptions::top(10))?;
    let rankings: Vec<Vec<usize>> = results
        .iter()
        .map(|r| r.iter().map(|m| m.id).collect())
        .collect();
    let oracle = ToleranceWindow {
        tolerance,
        database_len: database.len(),
    };
    let r = recall_at_n(&rankings, &oracle, &[1, 5, 10])
        .map_err(|e| PlaceError::Params(e.to_string()))?;
    let (r1, r5, r10) = (r[0], r[1], r[2]);
    let subset = Subset {
        oracle: &oracle,
        keep,
    };
    let distinguishable = (0..queries.len()).filter(|&q| subset.has_match(q)).count();
    let distinguishable_recall = if distinguishable == 0 {
        None
    } else {
        let d = recall_at_n(&rankings, &subset, &[1, 5, 10])
            .map_err(|e| PlaceError::Params(e.to_string()))?;
        Some([d[0], d[1], d[2]])
    };
    Ok(RecallReport {
        model: describer.name().to_string(),
        recall_at_1: r1,
        recall_at_5: r5,
        recall_at_10: r10,
        queries: queries.len(),
        distinguishable_recall,
        distinguishable_queries: distinguishable,
        database: database.len(),
        tolerance,
        ms_per_image: ms,
    })
}
