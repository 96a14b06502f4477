//! Place recognition: descriptor database, compressed index, raw baseline, geometric
//! verification and the loop closer.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use flowloop::geometry::{PinholeIntrinsics, Quat, Se3, Sim3, Vec3};
use flowloop::input::{FrameImage, FrameIndex};
use flowloop::pipeline::KeyframeId;
use flowloop::place_recognition::{
    CompressedIndex, DUPLICATE_GRAY_LEVELS, Describer, DescriptorDatabase, EntryMeta, IndexParams,
    KeyframeFeatures, Match, PlaceError, QueryOptions, RawDescriptor, Rejection, SpatialGate,
    TemporalWindow, VerifyParams, distinguishable_queries, dot, evaluate_recall, l2_normalize,
    load_images, verify_pair,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn meta(i: usize) -> EntryMeta {
    EntryMeta {
        label: i as u64,
        timestamp: i as f64,
        position: Some([i as f64, 0.0, 0.0]),
    }
}

fn random_unit(rng: &mut ChaCha8Rng, d: usize) -> Vec<f32> {
    let mut v: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    assert!(l2_normalize(&mut v));
    v
}

fn random_db(n: usize, d: usize, seed: u64) -> DescriptorDatabase {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut db = DescriptorDatabase::new(d);
    for i in 0..n {
        db.add(&random_unit(&mut rng, d), meta(i)).expect("add");
    }
    db
}

/// Brute force: every admitted entry scored and sorted (score desc, id asc).
fn brute(db: &DescriptorDatabase, q: &[f32], keep: impl Fn(usize) -> bool, k: usize) -> Vec<Match> {
    let mut all: Vec<Match> = db.rank_all(q).into_iter().filter(|m| keep(m.id)).collect();
    all.truncate(k);
    all
}

#[test]
fn exact_query_equals_brute_force_and_batch() {
    let (n, d) = (5000, 96);
    let db = random_db(n, d, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let queries: Vec<Vec<f32>> = (0..7).map(|_| random_unit(&mut rng, d)).collect();
    let opts = QueryOptions::top(10);
    let batch = db.query_batch(&queries.concat(), &opts).expect("batch");
    for (q, b) in queries.iter().zip(&batch) {
        let single = db.query(q, &opts).expect("query");
        let reference = brute(&db, q, |_| true, 10);
        assert_eq!(single.len(), 10);
        let ids: Vec<usize> = single.iter().map(|m| m.id).collect();
        let ref_ids: Vec<usize> = reference.iter().map(|m| m.id).collect();
        assert_eq!(ids, ref_ids);
        let batch_ids: Vec<usize> = b.iter().map(|m| m.id).collect();
        assert_eq!(batch_ids, ref_ids);
        for (a, r) in single.iter().zip(&reference) {
            assert!((a.score - r.score).abs() < 1e-5);
        }
        for (a, r) in b.iter().zip(&reference) {
            // faer's blocked product sums in another order than the dot product.
            assert!((a.score - r.score).abs() < 1e-5);
        }
    }
}

#[test]
fn ties_are_ordered_by_id() {
    let mut db = DescriptorDatabase::new(4);
    let a = [1.0f32, 0.0, 0.0, 0.0];
    let b = [0.0f32, 1.0, 0.0, 0.0];
    for (i, v) in [b, a, b, a, a].iter().enumerate() {
        db.add(v, meta(i)).expect("add");
    }
    let r = db.query(&a, &QueryOptions::top(4)).expect("query");
    let ids: Vec<usize> = r.iter().map(|m| m.id).collect();
    assert_eq!(ids, vec![1, 3, 4, 0]);
    let rb = db.query_batch(&a, &QueryOptions::top(4)).expect("batch");
    assert_eq!(rb[0].iter().map(|m| m.id).collect::<Vec<_>>(), ids);
}

#[test]
fn temporal_window_and_recent_ids_are_excluded() {
    let (n, d) = (300, 32);
    let db = random_db(n, d, 3);
    let q = db.descriptor(150).expect("entry").to_vec();
    let opts = QueryOptions {
        temporal: Some(TemporalWindow {
            query_time: 150.0,
            window_s: 20.5,
        }),
        before_id: Some(250),
        ..QueryOptions::top(15)
    };
    let r = db.query(&q, &opts).expect("query");
    let keep = |id: usize| !(130..=170).contains(&id) && id < 250;
    let reference = brute(&db, &q, keep, 15);
    assert_eq!(
        r.iter().map(|m| m.id).collect::<Vec<_>>(),
        reference.iter().map(|m| m.id).collect::<Vec<_>>()
    );
    assert!(r.iter().all(|m| keep(m.id)));
}

#[test]
fn spatial_gate_matches_a_brute_force_filter() {
    let (n, d) = (2000, 16);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut db = DescriptorDatabase::new(d);
    let mut pos = Vec::new();
    for i in 0..n {
        let p = [
            rng.random_range(-50.0..50.0),
            rng.random_range(-5.0..5.0),
            rng.random_range(-50.0..50.0),
        ];
        pos.push(p);
        // Every tenth entry has no position and must never pass a gate.
        let position = (!(i as usize).is_multiple_of(10)).then_some(p);
        db.add(
            &random_unit(&mut rng, d),
            EntryMeta {
                label: i as u64,
                timestamp: i as f64,
                position,
            },
        )
        .expect("add");
    }
    let center = [3.0, 0.5, -7.0];
    let radius = 12.0;
    let q = random_unit(&mut rng, d);
    let opts = QueryOptions {
        spatial: Some(SpatialGate { center, radius }),
        ..QueryOptions::top(2000)
    };
    let r = db.query(&q, &opts).expect("query");
    let inside = |id: usize| {
        !id.is_multiple_of(10)
            && (0..3)
                .map(|k| (pos[id][k] - center[k]).powi(2))
                .sum::<f64>()
                <= radius * radius
    };
    let reference = brute(&db, &q, inside, 2000);
    assert!(
        reference.len() > 20,
        "the gate should hold a few dozen entries"
    );
    assert_eq!(
        r.iter().map(|m| m.id).collect::<Vec<_>>(),
        reference.iter().map(|m| m.id).collect::<Vec<_>>()
    );
    // After moving an entry (a pose-graph correction) the gate follows it.
    let moved = reference[0].id;
    db.set_position(moved, [500.0, 0.0, 500.0]);
    let r2 = db.query(&q, &opts).expect("query");
    assert!(r2.iter().all(|m| m.id != moved));
    assert_eq!(r2.len(), reference.len() - 1);
    // A non-finite position is never inside a gate.
    let lost = reference[1].id;
    db.set_position(lost, [f64::NAN, 0.0, 0.0]);
    let r3 = db.query(&q, &opts).expect("query");
    assert!(r3.iter().all(|m| m.id != lost));
    assert_eq!(r3.len(), reference.len() - 2);
}

#[test]
fn save_load_round_trip_and_corrupt_files() {
    let db = random_db(50, 24, 5);
    let dir = common::tempdir();
    let path = dir.path().join("db.fvdb");
    db.save(&path).expect("save");
    let back = DescriptorDatabase::load(&path).expect("load");
    assert_eq!(back.len(), 50);
    assert_eq!(back.dim(), 24);
    assert_eq!(back.matrix(), db.matrix());
    for i in 0..50 {
        assert_eq!(back.meta(i), db.meta(i));
    }
    let bytes = std::fs::read(&path).expect("read");
    assert_eq!(bytes.len(), 20 + 50 * 40 + 50 * 24 * 4);

    let check = |data: &[u8], want_offset: u64, what: &str| {
        let p = dir.path().join("bad.fvdb");
        std::fs::write(&p, data).expect("write");
        match DescriptorDatabase::load(&p) {
            Err(PlaceError::Corrupt {
                path,
                offset,
                message,
            }) => {
                assert_eq!(path, p);
                assert_eq!(offset, want_offset, "{what}: {message}");
                assert!(
                    format!(
                        "{}",
                        PlaceError::Corrupt {
                            path,
                            offset,
                            message: message.clone()
                        }
                    )
                    .contains(&format!("byte {want_offset}"))
                );
            }
            other => panic!("{what}: expected a Corrupt error, got {other:?}"),
        }
    };
    let mut bad_magic = bytes.clone();
    bad_magic[0] = b'X';
    check(&bad_magic, 0, "magic");
    check(&bytes[..10], 10, "short header");
    let cut = bytes.len() - 7;
    check(&bytes[..cut], cut as u64, "truncated");
    let mut long = bytes.clone();
    long.extend_from_slice(&[0, 0, 0]);
    check(&long, bytes.len() as u64, "trailing");
    // Descriptor 3 scaled by 2: not unit norm.
    let mut scaled = bytes.clone();
    let base = 20 + 50 * 40 + 3 * 24 * 4;
    for k in 0..24 {
        let o = base + 4 * k;
        let v = f32::from_le_bytes([scaled[o], scaled[o + 1], scaled[o + 2], scaled[o + 3]]) * 2.0;
        scaled[o..o + 4].copy_from_slice(&v.to_le_bytes());
    }
    check(&scaled, base as u64, "non-unit descriptor");
    // Non-finite timestamp of entry 2.
    let mut nan_t = bytes.clone();
    let o = 20 + 2 * 40 + 8;
    nan_t[o..o + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    check(&nan_t, o as u64, "timestamp");
    // A missing file is an I/O error naming it.
    let missing = dir.path().join("missing.fvdb");
    let e = DescriptorDatabase::load(&missing).expect_err("missing");
    assert!(e.to_string().contains("missing.fvdb"), "{e}");
}

#[test]
fn bad_descriptors_are_rejected() {
    let mut db = DescriptorDatabase::new(3);
    assert!(matches!(
        db.add(&[1.0, 2.0], meta(0)),
        Err(PlaceError::Dimension {
            expected: 3,
            found: 2
        })
    ));
    assert!(matches!(
        db.add(&[0.0, 0.0, 0.0], meta(0)),
        Err(PlaceError::BadDescriptor { .. })
    ));
    assert!(matches!(
        db.add(&[f32::NAN, 0.0, 1.0], meta(0)),
        Err(PlaceError::BadDescriptor { .. })
    ));
    assert!(db.is_empty());
}

/// Low-rank descriptors with a decaying spectrum plus isotropic noise, as learned global
/// descriptors are; queries are noisy copies of database entries (revisits).
fn structured(
    n: usize,
    d: usize,
    rank: usize,
    seed: u64,
) -> (DescriptorDatabase, Vec<Vec<f32>>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let basis: Vec<Vec<f32>> = (0..rank).map(|_| random_unit(&mut rng, d)).collect();
    let sample = |rng: &mut ChaCha8Rng| -> Vec<f32> {
        let mut v = vec![0.0f32; d];
        for (r, b) in basis.iter().enumerate() {
            let c: f32 = rng.random_range(-1.0f32..1.0) / (1.0 + r as f32).sqrt();
            for (x, y) in v.iter_mut().zip(b) {
                *x += c * y;
            }
        }
        for x in &mut v {
            *x += 0.02 * rng.random_range(-1.0f32..1.0);
        }
        v
    };
    let mut db = DescriptorDatabase::new(d);
    for i in 0..n {
        db.add(&sample(&mut rng), meta(i)).expect("add");
    }
    let mut queries = Vec::new();
    let mut sources = Vec::new();
    for _ in 0..40 {
        let s = rng.random_range(0..n);
        let mut q = db.descriptor(s).expect("entry").to_vec();
        let noise = sample(&mut rng);
        for (x, y) in q.iter_mut().zip(&noise) {
            *x += 0.15 * y;
        }
        queries.push(q);
        sources.push(s);
    }
    (db, queries, sources)
}

#[test]
fn compressed_index_keeps_exact_neighbours_and_scores() {
    let (n, d) = (6000, 256);
    let (db, queries, sources) = structured(n, d, 48, 6);
    let index = CompressedIndex::build(
        &db,
        IndexParams {
            dims: 64,
            shortlist: 64,
            train_rows: 3000,
            ..IndexParams::default()
        },
    )
    .expect("build");
    assert_eq!(index.len(), n);
    assert_eq!(index.code_bytes(), n * 64);
    let ev = index.eigenvalues();
    assert!(ev.windows(2).all(|w| w[0] >= w[1]), "eigenvalues sorted");
    let opts = QueryOptions::top(10);
    let approx = index
        .query_batch(&db, &queries.concat(), &opts)
        .expect("query");
    let mut found = 0;
    let mut top1 = 0;
    for ((q, a), &s) in queries.iter().zip(&approx).zip(&sources) {
        let exact = db.query(q, &opts).expect("exact");
        let ids: std::collections::HashSet<usize> = exact.iter().map(|m| m.id).collect();
        found += a.iter().filter(|m| ids.contains(&m.id)).count();
        top1 += usize::from(a.first().is_some_and(|m| m.id == s));
        // Returned scores are exact cosines.
        let mut qn = q.clone();
        l2_normalize(&mut qn);
        for m in a {
            let e = dot(db.descriptor(m.id).expect("entry"), &qn);
            assert!((m.score - e).abs() < 1e-5);
        }
    }
    let recall = found as f64 / (10 * queries.len()) as f64;
    assert!(recall >= 0.95, "recall@10 against exact search {recall}");
    assert!(top1 >= 38, "source entry first in {top1} of 40");
    // Adding an entry keeps the index usable.
    let mut db2 = db.clone();
    let mut index2 = index.clone();
    let id = db2.add(&queries[0], meta(n)).expect("add");
    index2
        .add(db2.descriptor(id).expect("entry"))
        .expect("encode");
    let r = index2
        .query(&db2, &queries[0], &QueryOptions::top(1))
        .expect("query");
    assert_eq!(r[0].id, id);
    assert!((r[0].score - 1.0).abs() < 1e-5);
    // A stale index is refused.
    assert!(matches!(
        index.query(&db2, &queries[0], &opts),
        Err(PlaceError::Params(_))
    ));
}

fn gradient_image(w: u32, h: u32, gain: f32, offset: f32) -> FrameImage {
    FrameImage::Gray(image::GrayImage::from_fn(w, h, |x, y| {
        let v = ((x * 7 + y * 13) % 50) as f32 + 20.0;
        image::Luma([(v * gain + offset).round() as u8])
    }))
}

#[test]
fn raw_descriptor_is_normalised_and_affine_invariant() {
    let raw = RawDescriptor {
        width: 16,
        height: 8,
    };
    let a = raw
        .describe(&gradient_image(16, 8, 1.0, 0.0))
        .expect("describe");
    let b = raw
        .describe(&gradient_image(16, 8, 2.0, 30.0))
        .expect("describe");
    assert_eq!(a.len(), 128);
    let norm: f32 = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5);
    assert!(a.iter().sum::<f32>().abs() < 1e-4);
    // The gain of 2 is exact in u8 here, so the descriptors are equal.
    let c = dot(&a, &b);
    assert!((c - 1.0).abs() < 1e-5, "cosine {c}");
    // Downsampling a 4x-upscaled image gives the original thumbnail (box-exact here).
    let big = gradient_image(64, 32, 1.0, 0.0);
    let d = raw.describe(&big).expect("describe");
    assert_eq!(d.len(), 128);
}

/// Raw baseline on Nordland summer (database) vs winter (queries), +-1 file. The reference
/// values come from an independent numpy computation on the same files (gray = Rec. 709 luma,
/// as the `image` crate converts, zero mean, unit norm, cosine):
///
/// ```python
/// g = lambda f: np.asarray(Image.open(f).convert('RGB'), np.float64) @ [0.2126, 0.7152, 0.0722]
/// ```
#[test]
fn nordland_raw_baseline_matches_reference() {
    let root = common::shared_data("vpr/nordland-64x32");
    let db = load_images(&root.join("summer")).expect("summer");
    let q = load_images(&root.join("winter")).expect("winter");
    assert_eq!((db.len(), q.len()), (500, 500));
    let r = evaluate_recall(&RawDescriptor::default(), &db, &q, 1).expect("eval");
    assert!((r.recall_at_1 - NORDLAND_RAW[0]).abs() <= 0.0045, "{r:?}");
    assert!((r.recall_at_5 - NORDLAND_RAW[1]).abs() <= 0.0045, "{r:?}");
    assert!((r.recall_at_10 - NORDLAND_RAW[2]).abs() <= 0.0045, "{r:?}");
}

const NORDLAND_RAW: [f64; 3] = [0.308, 0.488, 0.568];

/// Nordland's held-out files 0..249 hold 94 queries whose summer image has a near-duplicate more
/// than one file away (mean absolute gray difference < 2 of 255): black frames 0-16, a station
/// stop 128-178, a tunnel 187-201, a stop 220-234. The count and the raw baseline over the other
/// 156 come from the same numpy computation as above (65 of 156 at rank 1: 0.417).
#[test]
fn nordland_held_out_queries_without_a_distinguishable_place_are_counted() {
    let root = common::shared_data("vpr/nordland-64x32");
    let mut db = load_images(&root.join("summer")).expect("summer");
    let mut q = load_images(&root.join("winter")).expect("winter");
    db.truncate(250);
    q.truncate(250);
    let keep = distinguishable_queries(&db, 1, DUPLICATE_GRAY_LEVELS);
    let left_out: Vec<usize> = (0..250).filter(|&i| !keep[i]).collect();
    assert_eq!(left_out.len(), 94, "{left_out:?}");
    for i in [0, 16, 128, 150, 178, 190, 225] {
        assert!(left_out.contains(&i), "query {i}: {left_out:?}");
    }
    for i in [17, 100, 127, 179, 210, 249] {
        assert!(!left_out.contains(&i), "query {i}: {left_out:?}");
    }
    let r = evaluate_recall(&RawDescriptor::default(), &db, &q, 1).expect("eval");
    assert_eq!(r.distinguishable_queries, 156);
    let d = r.distinguishable_recall.expect("156 queries");
    assert!((d[0] - 65.0 / 156.0).abs() < 1e-9, "{r:?}");
    assert!((r.recall_at_1 - 0.276).abs() < 1e-9, "{r:?}");
}

/// A database that repeats one picture (a standing vehicle): its queries are not
/// distinguishable, those of distinct pictures are, and the tolerance window itself is allowed
/// to repeat.
#[test]
fn repeated_pictures_are_not_distinguishable() {
    let picture = |k: u32| {
        FrameImage::Gray(image::GrayImage::from_fn(64, 32, move |x, y| {
            image::Luma([((x * (k + 3) + y * (2 * k + 1)) % 200) as u8 + 20])
        }))
    };
    // 0-3 distinct, 4-8 the same picture (4 of them with 1 gray level of noise), 9 distinct.
    let mut db: Vec<FrameImage> = (0..4).map(picture).collect();
    for n in 0..5u8 {
        let FrameImage::Gray(mut g) = picture(7) else {
            unreachable!()
        };
        g.pixels_mut().for_each(|p| p.0[0] += n % 2);
        db.push(FrameImage::Gray(g));
    }
    db.push(picture(11));
    let keep = distinguishable_queries(&db, 1, DUPLICATE_GRAY_LEVELS);
    assert_eq!(
        keep,
        [
            true, true, true, true, false, false, false, false, false, true
        ]
    );
    // Two equal neighbours are within the tolerance: still distinguishable.
    let pair = vec![picture(1), picture(1), picture(2), picture(3)];
    assert_eq!(
        distinguishable_queries(&pair, 1, DUPLICATE_GRAY_LEVELS),
        [true, true, true, true]
    );
    // Tolerance 0: the pair is ambiguous.
    assert_eq!(
        distinguishable_queries(&pair, 0, DUPLICATE_GRAY_LEVELS),
        [false, false, true, true]
    );
}

/// A random 3-D scene seen by two cameras; ORB-like features with unique random descriptors.
struct TwoViews {
    query: KeyframeFeatures,
    matched: KeyframeFeatures,
    /// Ground-truth `matched_from_query` in local map units.
    truth: Sim3,
}

fn two_views(seed: u64, outliers: usize, scale_q: f64) -> TwoViews {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let k = PinholeIntrinsics::new(320.0, 320.0, 320.0, 240.0, 640, 480).expect("intrinsics");
    // matched camera at the origin; query camera moved and rotated.
    let world_from_m = Se3::identity();
    let world_from_q = Se3::new(
        Quat::from_euler_angles(0.03, -0.2, 0.02),
        Vec3::new(0.8, -0.1, 0.4),
    );
    let mut q = KeyframeFeatures {
        frame_index: FrameIndex(100),
        intrinsics: k,
        keypoints: Vec::new(),
        descriptors: Vec::new(),
        points: Vec::new(),
    };
    let mut m = KeyframeFeatures {
        frame_index: FrameIndex(5),
        ..q.clone()
    };
    let mut n = 0;
    while n < 300 {
        let pw = Vec3::new(
            rng.random_range(-6.0..6.0),
            rng.random_range(-3.0..3.0),
            rng.random_range(4.0..20.0),
        );
        let pm = world_from_m.inverse().transform_point(&pw);
        let pq = world_from_q.inverse().transform_point(&pw);
        let (Some(um), Some(uq)) = (k.project(&pm), k.project(&pq)) else {
            continue;
        };
        if !(0.0..640.0).contains(&um.0) || !(0.0..480.0).contains(&um.1) {
            continue;
        }
        if !(0.0..640.0).contains(&uq.0) || !(0.0..480.0).contains(&uq.1) {
            continue;
        }
        let desc: [u8; 32] = rng.random();
        m.keypoints.push([um.0 as f32, um.1 as f32]);
        m.descriptors.push(desc);
        m.points.push(Some([pm.x as f32, pm.y as f32, pm.z as f32]));
        q.keypoints.push([uq.0 as f32, uq.1 as f32]);
        q.descriptors.push(desc);
        // Query map in its own units (scale_q local units per metre).
        let s = pq * scale_q;
        q.points.push(Some([s.x as f32, s.y as f32, s.z as f32]));
        n += 1;
    }
    // Outliers: same descriptor at unrelated positions.
    for _ in 0..outliers {
        let desc: [u8; 32] = rng.random();
        m.keypoints
            .push([rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)]);
        m.descriptors.push(desc);
        m.points.push(Some([
            rng.random_range(-5.0..5.0),
            0.0,
            rng.random_range(3.0..15.0),
        ]));
        q.keypoints
            .push([rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)]);
        q.descriptors.push(desc);
        q.points.push(Some([
            rng.random_range(-5.0..5.0),
            0.0,
            rng.random_range(3.0..15.0),
        ]));
    }
    // matched_from_query (metres in m, local units in q): X_m = m_from_q (X_q / scale_q).
    let m_from_q = world_from_m.inverse() * world_from_q;
    let truth = Sim3::new(m_from_q.rotation, m_from_q.translation, 1.0 / scale_q);
    TwoViews {
        query: q,
        matched: m,
        truth,
    }
}

#[test]
fn verification_recovers_sim3_with_outliers() {
    let v = two_views(7, 90, 2.5);
    let r = verify_pair(&v.query, &v.matched, &VerifyParams::default()).expect("verified");
    assert!(r.scale_measured);
    assert!(r.sim3_inliers >= 250, "{} 3-D inliers", r.sim3_inliers);
    let e = v.truth.inverse() * r.matched_from_query;
    let rot_err = e.rotation.angle().to_degrees();
    assert!(rot_err < 0.05, "rotation error {rot_err} deg");
    assert!((r.matched_from_query.scale / v.truth.scale - 1.0).abs() < 1e-3);
    let t_err = (r.matched_from_query.translation - v.truth.translation).norm();
    assert!(t_err < 0.01, "translation error {t_err}");
    // The information comes from the 3-D residual scatter: finite and positive on the diagonal
    // (noise-free views give a large translation block, so no ordering between blocks holds).
    for i in 0..7 {
        let d = r.information[(i, i)];
        assert!(d.is_finite() && d > 0.0, "information[{i}] = {d}");
    }
}

#[test]
fn verification_rejects_unrelated_views() {
    let a = two_views(8, 0, 1.0);
    let b = two_views(9, 0, 1.0);
    // Different scenes: no shared descriptors.
    let r = verify_pair(&a.query, &b.matched, &VerifyParams::default());
    assert!(r.is_err(), "{r:?}");
    // Same descriptors but geometrically inconsistent positions (shuffled keypoints).
    let mut c = two_views(10, 0, 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for i in (1..c.query.keypoints.len()).rev() {
        let j = rng.random_range(0..=i);
        c.query.keypoints.swap(i, j);
        c.query.points.swap(i, j);
    }
    let r = verify_pair(&c.query, &c.matched, &VerifyParams::default());
    assert!(r.is_err(), "{r:?}");
}

/// A revisit whose local maps share no point (the query has none): the translation length
/// comes from the matched keyframe's map alone (2-D/3-D), the scale stays unmeasured.
#[test]
fn without_shared_points_the_translation_comes_from_the_matched_map() {
    let mut v = two_views(12, 20, 1.0);
    for p in &mut v.query.points {
        *p = None;
    }
    let r = verify_pair(&v.query, &v.matched, &VerifyParams::default()).expect("2-D/3-D");
    assert!(r.translation_measured && !r.scale_measured);
    assert!(r.sim3_inliers >= 250, "{} 2-D/3-D inliers", r.sim3_inliers);
    let rot_err = (v.truth.rotation.inverse() * r.matched_from_query.rotation)
        .angle()
        .to_degrees();
    assert!(rot_err < 0.05, "rotation error {rot_err} deg");
    // Noise-free pixels (f32): the translation in the matched map's metres to 1 cm.
    let t_err = (r.matched_from_query.translation - v.truth.translation).norm();
    assert!(t_err < 0.01, "translation error {t_err}");
    assert_eq!(r.matched_from_query.scale, 1.0);
    let info = &r.information;
    assert!(info[(0, 0)] > 1.0 && info[(3, 3)] > 1.0);
    // The unmeasured scale: negligible, but the edge stays usable by the graph solver
    // (condition number 1e8, the solver accepts up to 1e12).
    let largest = info.diagonal().max();
    assert!(
        info[(6, 6)] <= 1e-7 * largest && info[(6, 6)] >= 1e-9 * largest,
        "{info}"
    );
    let eig = info.symmetric_eigenvalues();
    assert!(eig.min() > 1e-10 * eig.max(), "{eig}");
    // Without the stage the pair is rejected for want of shared points.
    let off = VerifyParams {
        matched_map_translation: false,
        ..VerifyParams::default()
    };
    let r = verify_pair(&v.query, &v.matched, &off);
    assert!(matches!(r, Err(Rejection::FewPoints(_))), "{r:?}");

    // Eight shared points, too few for the 3-D/3-D fit, still give the relative scale.
    let mut v = two_views(14, 20, 2.5);
    for p in v.query.points.iter_mut().skip(8) {
        *p = None;
    }
    let r = verify_pair(&v.query, &v.matched, &VerifyParams::default()).expect("2-D/3-D");
    assert!(r.translation_measured && r.scale_measured);
    let ds = r.matched_from_query.scale / v.truth.scale - 1.0;
    assert!(ds.abs() < 1e-3, "scale error {ds}");
    let t_err = (r.matched_from_query.translation - v.truth.translation).norm();
    assert!(t_err < 0.01, "translation error {t_err}");
    assert!(r.information[(6, 6)] > 1.0);
}

/// The caps on a loop's scale and length information (`min_scale_std`, `min_length_std`):
/// with them the scale variance is at least 0.05^2 and the translation block's largest entry
/// at most 1 / (0.05 |t|)^2, its shape unchanged; without them the noise-free pair states more.
#[test]
fn loop_scale_and_length_information_are_capped() {
    let v = two_views(14, 20, 2.5);
    let uncapped = VerifyParams {
        min_scale_std: 0.0,
        min_length_std: 0.0,
        ..VerifyParams::default()
    };
    let free = verify_pair(&v.query, &v.matched, &uncapped).expect("uncapped");
    let capped = verify_pair(&v.query, &v.matched, &VerifyParams::default()).expect("capped");
    assert!(free.scale_measured && capped.scale_measured);
    let len = capped.matched_from_query.translation.norm();
    let length_cap = (0.05 * len).powi(2).recip();
    let (fi, ci) = (&free.information, &capped.information);
    assert!(fi[(6, 6)] > 400.0 && fi[(0, 0)] > length_cap, "{fi}");
    assert!((ci[(6, 6)] - 400.0).abs() < 1e-9, "{ci}");
    let top = (0..3).map(|i| ci[(i, i)]).fold(0.0, f64::max);
    assert!(
        (top - length_cap).abs() < 1e-9 * length_cap,
        "{top} vs {length_cap}"
    );
    let f = ci[(0, 0)] / fi[(0, 0)];
    for i in 0..3 {
        for j in 0..3 {
            assert!((ci[(i, j)] - f * fi[(i, j)]).abs() <= 1e-9 * fi[(i, j)].abs().max(1.0));
        }
        // Rotation untouched.
        assert_eq!(ci[(i + 3, i + 3)], fi[(i + 3, i + 3)]);
    }
    assert_eq!(
        capped.matched_from_query.translation,
        free.matched_from_query.translation
    );
}

#[test]
fn rotation_only_loops_say_so_in_their_information() {
    let mut v = two_views(12, 20, 1.0);
    for p in v.query.points.iter_mut().chain(&mut v.matched.points) {
        *p = None;
    }
    let strict = verify_pair(&v.query, &v.matched, &VerifyParams::default());
    assert!(strict.is_err());
    let params = VerifyParams {
        allow_rotation_only: true,
        ..VerifyParams::default()
    };
    let r = verify_pair(&v.query, &v.matched, &params).expect("rotation only");
    assert!(!r.scale_measured);
    let rot_err = (v.truth.rotation.inverse() * r.matched_from_query.rotation)
        .angle()
        .to_degrees();
    assert!(rot_err < 0.2, "rotation error {rot_err} deg");
    for k in [0, 1, 2, 6] {
        assert!(r.information[(k, k)] <= 1e-6);
    }
    assert!(r.information[(3, 3)] > 1.0);
}

#[test]
fn triangulation_between_keyframes_recovers_points() {
    let v = two_views(13, 0, 1.0);
    // Treat matched as the previous keyframe and query as the new one, both without points.
    let mut prev = v.matched.clone();
    let mut cur = v.query.clone();
    let truth_prev: Vec<_> = prev.points.clone();
    let truth_cur: Vec<_> = cur.points.clone();
    prev.points.iter_mut().for_each(|p| *p = None);
    cur.points.iter_mut().for_each(|p| *p = None);
    // prev_from_cur = truth (scale 1).
    let n = cur.triangulate_with(&mut prev, &v.truth, &VerifyParams::default());
    assert!(n >= 250, "{n} points");
    for (est, gt) in cur
        .points
        .iter()
        .zip(&truth_cur)
        .chain(prev.points.iter().zip(&truth_prev))
    {
        if let (Some(e), Some(g)) = (est, gt) {
            let d: f32 = (0..3).map(|k| (e[k] - g[k]).powi(2)).sum::<f32>().sqrt();
            let z = g[2].abs();
            assert!(d < 2e-3 * z, "point error {d} at depth {z}");
        }
    }
}

#[cfg(feature = "learned")]
mod learned {
    use candle_core::{DType, Device, Tensor, Var};
    use candle_nn::{VarBuilder, VarMap};
    use flowloop::input::FrameImage;
    use flowloop::place_recognition::Describer;
    use flowloop::place_recognition::learned::distill::{
        at_distance, attention_map, best_teacher, hwgq, hwgq_step, info_nce, shared_knowledge,
        symmetric_kl, teacher_mutual_loss,
    };
    use flowloop::place_recognition::learned::train::{optimizer, rng};
    use flowloop::place_recognition::learned::{
        KdMode, LearnedDescriber, MixedSource, PlaceBank, PlaceBatch, PlaceSource, StudentTrainer,
        TeacherSet, TrainParams, VprNet, VprNetConfig, load_networks, save_weights,
        seeded_var_builder,
    };
    use rand::SeedableRng;

    fn images(b: usize, seed: u64) -> Tensor {
        let mut rng = super::ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..b * 3 * 32 * 64)
            .map(|_| super::Rng::random_range(&mut rng, 0.0f32..1.0))
            .collect();
        Tensor::from_vec(v, (b, 3, 32, 64), &Device::Cpu).expect("tensor")
    }

    fn noise(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = super::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| super::Rng::random_range(&mut rng, -1.0f32..1.0))
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    fn tiny_teacher() -> VprNetConfig {
        VprNetConfig {
            dims: vec![8, 16, 16],
            heads: vec![1, 2, 2],
            mix_depth: 1,
            out_channels: 8,
            out_rows: 4,
            ..VprNetConfig::teacher()
        }
    }

    fn tiny_student() -> VprNetConfig {
        VprNetConfig {
            dims: vec![4, 8, 8],
            depths: vec![1, 1, 1],
            heads: vec![1, 1, 1],
            mix_depth: 1,
            out_channels: 8,
            out_rows: 4,
            ..VprNetConfig::student()
        }
    }

    #[test]
    fn output_shapes_of_both_architectures() {
        let dev = Device::Cpu;
        for cfg in [VprNetConfig::teacher(), VprNetConfig::student()] {
            let vm = VarMap::new();
            let net = VprNet::new(seeded_var_builder(&vm, 1), &cfg).expect("net");
            let o = net.forward(&images(3, 1)).expect("forward");
            assert_eq!(o.descriptor.dims(), &[3, cfg.descriptor_dim()]);
            let dims = cfg.feature_dims();
            assert_eq!(o.features.len(), dims.len());
            for (j, f) in o.features.iter().enumerate() {
                let (h, w) = cfg.stage_size(if j < cfg.dims.len() { j } else { 0 });
                assert_eq!(f.dims(), &[3, dims[j], h, w], "layer {j}");
            }
            let n = o
                .descriptor
                .sqr()
                .unwrap()
                .sum(1)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert!(n.iter().all(|v| (v - 1.0).abs() < 1e-4), "{n:?}");
        }
        assert!(
            VprNet::new(
                VarBuilder::from_varmap(&VarMap::new(), DType::F32, &dev),
                &VprNetConfig {
                    input_height: 30,
                    ..VprNetConfig::student()
                }
            )
            .is_err()
        );
    }

    fn grads_of_all(vm: &VarMap, loss: &Tensor) -> Vec<String> {
        let g = loss.backward().expect("backward");
        let data = vm.data().lock().expect("lock");
        let mut missing: Vec<String> = data
            .iter()
            .filter(|(_, v)| {
                g.get(v.as_tensor()).is_none_or(|t| {
                    t.abs()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                        == 0.0
                })
            })
            .map(|(k, _)| k.clone())
            .collect();
        missing.sort();
        missing
    }

    #[test]
    fn every_teacher_parameter_gets_a_gradient() {
        let t = TeacherSet::new(&tiny_teacher(), 2, 3).expect("teachers");
        let p = TrainParams::default();
        let batch = PlaceBatch {
            easy: images(4, 2),
            hard: images(4, 3),
        };
        // The losses of one teacher step, built by hand to get the graph.
        let both = Tensor::cat(&[&batch.easy, &batch.hard], 0).unwrap();
        let mut total = Tensor::zeros((), DType::F32, &Device::Cpu).unwrap();
        let mut maps = Vec::new();
        for net in &t.nets {
            let o = net.forward(&both).unwrap();
            let e = o.descriptor.narrow(0, 0, 4).unwrap();
            let h = o.descriptor.narrow(0, 4, 4).unwrap();
            total = (total + info_nce(&e, &h, p.tau).unwrap()).unwrap();
            for f in &o.features {
                total = (total + f.sqr().unwrap().mean_all().unwrap()).unwrap();
            }
            maps.push(attention_map(o.final_map().unwrap(), 2).unwrap());
        }
        let best = best_teacher(&maps).unwrap();
        total = (total + teacher_mutual_loss(&maps, &best).unwrap()).unwrap();
        let missing = grads_of_all(&t.varmap, &total);
        assert!(missing.is_empty(), "no gradient for {missing:?}");
    }

    #[test]
    fn student_step_trains_every_parameter_and_lowers_the_loss() {
        let teachers = TeacherSet::new(&tiny_teacher(), 2, 5).expect("teachers");
        let mut s = StudentTrainer::new(&tiny_student(), &tiny_teacher(), 2, KdMode::Full, 6)
            .expect("student");
        let p = TrainParams {
            lr: 3e-3,
            ..TrainParams::default()
        };
        let before: Vec<(String, Vec<f32>)> = {
            let d = s.varmap.data().lock().unwrap();
            let mut v: Vec<_> = d
                .iter()
                .map(|(k, v)| {
                    (
                        k.clone(),
                        v.as_tensor()
                            .flatten_all()
                            .unwrap()
                            .to_vec1::<f32>()
                            .unwrap(),
                    )
                })
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let mut opt = optimizer(&s.varmap, &p).expect("opt");
        let batch = PlaceBatch {
            easy: images(6, 7),
            hard: (images(6, 7) * 0.3).unwrap(),
        };
        let step = flowloop::place_recognition::learned::distill::hwgq_step(p.hwgq_bits);
        let first = s
            .step(&teachers.nets, step, &mut opt, &batch, &p)
            .expect("step");
        assert!(first.soft > 0.0 && first.hard > 0.0, "{first:?}");
        let mut last = first.clone();
        for _ in 0..40 {
            last = s
                .step(&teachers.nets, step, &mut opt, &batch, &p)
                .expect("step");
        }
        assert!(last.total < 0.5 * first.total, "{first:?} -> {last:?}");
        let d = s.varmap.data().lock().unwrap();
        for (k, v0) in &before {
            let v1 = d[k]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let changed = v0.iter().zip(&v1).any(|(a, b)| a != b);
            assert!(changed, "parameter {k} never changed");
        }
    }

    #[test]
    fn hwgq_matches_the_published_two_bit_step() {
        // Cai et al. 2017 (HWGQ), uniform quantiser of the half-normal: 2 bits -> 0.538.
        let s2 = hwgq_step(2);
        assert!((s2 - 0.538).abs() < 5e-3, "{s2}");
        let s1 = hwgq_step(1);
        assert!(s1 > s2);
        let dev = Device::Cpu;
        let x = Tensor::new(&[-2.0f32, -0.1, 0.0, 0.3, 1.0, 5.0], &dev).unwrap();
        let q = hwgq(&x, s2, 2).unwrap().to_vec1::<f32>().unwrap();
        let rms = (x
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap())
        .sqrt();
        let delta = rms * s2 as f32;
        for (v, qv) in [-2.0f32, -0.1, 0.0, 0.3, 1.0, 5.0].iter().zip(&q) {
            let expect = if *v == 0.0 {
                0.0
            } else {
                v.signum() * (v.abs() / delta).round().clamp(1.0, 3.0) * delta
            };
            assert!((qv - expect).abs() < 1e-5, "{v} -> {qv}, expected {expect}");
        }
    }

    #[test]
    fn distillation_losses_have_their_defining_properties() {
        let dev = Device::Cpu;
        let a = noise(&[4, 6, 2, 3], 21);
        let qa = attention_map(&a, 2).unwrap();
        // Q = sum_c A_c^2.
        let manual = a.sqr().unwrap().sum(1).unwrap().reshape((4, 6)).unwrap();
        let d = (&qa - manual)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-5);
        let zero = at_distance(&qa, &(&qa * 3.0).unwrap(), 1.0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(zero < 1e-9, "AT distance is scale invariant: {zero}");
        // The hard distance is zero at a perfect match and grows otherwise.
        let hard = at_distance(&qa, &qa, 0.6)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(hard.abs() < 1e-7, "{hard}");
        let qb = attention_map(&noise(&[4, 6, 2, 3], 25), 2).unwrap();
        let soft_ab = at_distance(&qa, &qb, 1.0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let hard_ab = at_distance(&qa, &qb, 0.6)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        // mean((t - 0.6 s)^2) - 0.16/N = 0.6 * soft (both reduce to 1 - cos terms).
        assert!(
            (hard_ab - 0.6 * soft_ab).abs() < 1e-6,
            "{hard_ab} vs {soft_ab}"
        );
        let f = noise(&[5, 8], 22);
        let kl0 = symmetric_kl(&f, &f, 0.5)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(kl0.abs() < 1e-6);
        let g = noise(&[5, 8], 23);
        let kl1 = symmetric_kl(&f, &g, 0.5)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let kl2 = symmetric_kl(&g, &f, 0.5)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            kl1 > 0.0 && (kl1 - kl2).abs() < 1e-5,
            "symmetric: {kl1} {kl2}"
        );
        // Shared knowledge with phi = 0 is the mean; large phi selects one teacher.
        let b = noise(&[4, 6, 2, 3], 24);
        let phi = Tensor::new(&[0.0f32, 0.0], &dev).unwrap();
        let s = shared_knowledge(&[a.clone(), b.clone()], &phi).unwrap();
        let mean = ((&a + &b).unwrap() * 0.5).unwrap();
        assert!(
            (s - mean)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                < 1e-6
        );
        let phi = Tensor::new(&[30.0f32, 0.0], &dev).unwrap();
        let s = shared_knowledge(&[a.clone(), b], &phi).unwrap();
        assert!(
            (s - &a)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                < 1e-5
        );
        // Best teacher: the most peaked map (ratio of its two largest values).
        let m0 = Tensor::new(&[[1.0f32, 2.0, 3.0], [5.0, 1.0, 1.0]], &dev).unwrap();
        let m1 = Tensor::new(&[[1.0f32, 1.0, 9.0], [1.0, 2.0, 3.0]], &dev).unwrap();
        assert_eq!(best_teacher(&[m0.clone(), m1.clone()]).unwrap(), vec![1, 0]);
        let ml = teacher_mutual_loss(&[m0.clone(), m0], &[0, 1])
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            ml.abs() < 1e-9,
            "identical teachers need no mutual learning"
        );
        // InfoNCE: perfectly separated unit descriptors give a small loss, swapped a large one.
        let e = Tensor::eye(4, DType::F32, &dev).unwrap();
        let good = info_nce(&e, &e, 0.07).unwrap().to_scalar::<f32>().unwrap();
        let perm = Tensor::new(&[1u32, 0, 3, 2], &dev).unwrap();
        let bad = info_nce(&e, &e.index_select(&perm, 0).unwrap(), 0.07)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(good < 1e-5 && bad > 10.0, "{good} {bad}");
        let _ = Var::zeros(1, DType::F32, &dev);
        let _ = rng(0);
    }

    /// Place `i` of a bank is a constant image of value `i / 64` (well-lit view) and its hard
    /// view a darker copy, so a batch's places can be read back from its `easy` tensor.
    fn constant_pairs(n: usize, offset: usize) -> (Vec<FrameImage>, Vec<FrameImage>) {
        let img = |v: u8| FrameImage::Rgb(image::RgbImage::from_pixel(64, 32, image::Rgb([v; 3])));
        (0..n)
            .map(|i| {
                let v = (4 * (i + offset)) as u8;
                (img(v), img(v / 2))
            })
            .unzip()
    }

    fn places_of(batch: &PlaceBatch) -> Vec<usize> {
        let v = batch
            .easy
            .mean((1, 2, 3))
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        v.iter()
            .map(|x| (x * 255.0 / 4.0).round() as usize)
            .collect()
    }

    #[test]
    fn aligned_pairs_mix_with_another_source_and_keep_neighbours_apart() {
        let (db, q) = constant_pairs(12, 0);
        let mut real = PlaceBank::from_aligned(&db, &q, 32, 64).expect("bank");
        real.exclusion = 1;
        let (db2, q2) = constant_pairs(20, 30);
        let mut synth = PlaceBank::from_aligned(&db2, &q2, 32, 64).expect("bank");
        let mut r = rng(3);
        for _ in 0..50 {
            let b = real.batch(5, &mut r).expect("batch");
            let mut p = places_of(&b);
            p.sort_unstable();
            // Drawn at least two files apart: no neighbour is a false negative.
            assert!(p.windows(2).all(|w| w[1] >= w[0] + 2), "{p:?}");
        }
        let mut mixed = MixedSource {
            primary: &mut synth,
            secondary: &mut real,
            share: 0.25,
        };
        let b = mixed.batch(8, &mut r).expect("mixed");
        assert_eq!(b.easy.dims(), &[8, 3, 32, 64]);
        assert_eq!(b.hard.dims(), &[8, 3, 32, 64]);
        let p = places_of(&b);
        // 6 of 8 from the primary source (places 30..50), 2 from the real pairs (0..12).
        assert!(p[..6].iter().all(|&i| (30..50).contains(&i)), "{p:?}");
        assert!(p[6..].iter().all(|&i| i < 12), "{p:?}");
        // Too many places for the exclusion window, mismatched folders, a bad share.
        real.exclusion = 5;
        let e = real.batch(4, &mut r).expect_err("cannot fit");
        assert!(e.to_string().contains("apart"), "{e}");
        assert!(PlaceBank::from_aligned(&db, &q[..3], 32, 64).is_err());
        let mut bad = MixedSource {
            primary: &mut synth,
            secondary: &mut real,
            share: 1.5,
        };
        assert!(bad.batch(4, &mut r).is_err());
    }

    #[test]
    fn student_fine_tuning_starts_from_the_saved_weights() {
        let t = tiny_teacher();
        let a = StudentTrainer::new(&tiny_student(), &t, 1, KdMode::Full, 1).expect("a");
        let dir = crate::common::tempdir();
        let path = dir.path().join("student.safetensors");
        save_weights(&a.varmap, &["student"], &tiny_student(), &path).expect("save");
        let b = StudentTrainer::new(&tiny_student(), &t, 1, KdMode::Full, 2).expect("b");
        let x = images(2, 4);
        let da = a.net.forward(&x).unwrap().descriptor;
        let max_diff = |n: &VprNet| {
            let d = (&da - n.forward(&x).unwrap().descriptor).unwrap();
            d.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let before = max_diff(&b.net);
        assert!(before > 1e-3, "two seeds should differ: {before}");
        b.init_from(&path).expect("init");
        let after = max_diff(&b.net);
        assert!(after < 1e-6, "{after}");
        // Weights of another architecture: the error names the file and the tensor.
        let other = VprNetConfig {
            dims: vec![8, 8, 8],
            ..tiny_student()
        };
        let c = StudentTrainer::new(&other, &t, 1, KdMode::Full, 3).expect("c");
        let e = c.init_from(&path).expect_err("mis-shaped");
        assert!(
            e.to_string().contains("student.safetensors") && e.to_string().contains("shape"),
            "{e}"
        );
    }

    /// Nordland's held-out files 0..249 (summer database, winter queries) and the shipped
    /// student.
    fn held_out_nordland_and_student() -> (Vec<FrameImage>, Vec<FrameImage>, LearnedDescriber) {
        use flowloop::place_recognition::learned::default_weights_dir;
        use flowloop::place_recognition::load_images;
        let root = crate::common::shared_data("vpr/nordland-64x32");
        let mut db = load_images(&root.join("summer")).expect("summer");
        let mut q = load_images(&root.join("winter")).expect("winter");
        db.truncate(250);
        q.truncate(250);
        let student =
            LearnedDescriber::load_student(&default_weights_dir().join("student.safetensors"))
                .expect("shipped student");
        (db, q, student)
    }

    /// The shipped student (fine-tuned on Nordland files 250..499) against the raw thumbnail on
    /// the held-out files 0..249, summer database, winter queries, tolerance 1. Measured: student
    /// R@1 0.388 / R@5 0.588, raw 0.276 / 0.464 (README, `weights/vpr/provenance.json`); over the
    /// 156 distinguishable queries R@1 0.609 (issue #14's goal: 0.60), raw 0.417.
    #[test]
    fn shipped_student_beats_the_raw_baseline_on_held_out_nordland() {
        use flowloop::place_recognition::{RawDescriptor, evaluate_recall};
        let (db, q, student) = held_out_nordland_and_student();
        let s = evaluate_recall(&student, &db, &q, 1).expect("student");
        let r = evaluate_recall(&RawDescriptor::default(), &db, &q, 1).expect("raw");
        assert!((r.recall_at_1 - 0.276).abs() < 0.0045, "{r:?}");
        assert!((s.recall_at_1 - 0.388).abs() < 0.0125, "{s:?}");
        // Over the 156 distinguishable queries: 0.609 (raw 0.417).
        let d = s.distinguishable_recall.expect("156 queries");
        assert!((d[0] - 0.609).abs() < 0.02, "{s:?}");
        assert!(d[0] >= 0.60, "{s:?}");
        assert!(s.recall_at_1 > r.recall_at_1 + 0.04, "{s:?} vs {r:?}");
        assert!(s.recall_at_5 > r.recall_at_5 + 0.06, "{s:?} vs {r:?}");
    }

    /// The shipped teachers were fine-tuned on Nordland files 250..499 (mirrored at random):
    /// on the held-out files the best of them, teacher2, beats the raw thumbnail, R@1 0.324 over
    /// all 250 queries and 0.506 over the 156 distinguishable ones (raw 0.276 / 0.417); the
    /// student is above it (0.388 / 0.609).
    #[test]
    fn the_best_shipped_teacher_beats_the_raw_baseline_on_held_out_nordland() {
        use flowloop::place_recognition::learned::{default_weights_dir, load_networks};
        use flowloop::place_recognition::{RawDescriptor, evaluate_recall};
        let (db, q, _) = held_out_nordland_and_student();
        let (_, nets) =
            load_networks(&default_weights_dir().join("teachers.safetensors")).expect("teachers");
        let (name, net) = nets
            .into_iter()
            .find(|(name, _)| name == "teacher2")
            .expect("teacher2");
        let t = evaluate_recall(&LearnedDescriber::new(net, name), &db, &q, 1).expect("teacher");
        let r = evaluate_recall(&RawDescriptor::default(), &db, &q, 1).expect("raw");
        assert!((t.recall_at_1 - 0.324).abs() < 0.0125, "{t:?}");
        let (dt, dr) = (
            t.distinguishable_recall.expect("156")[0],
            r.distinguishable_recall.expect("156")[0],
        );
        assert!((dt - 0.506).abs() < 0.02, "{t:?}");
        assert!(dt > dr + 0.05, "teacher {dt} vs raw {dr}");
    }

    /// The student and the raw thumbnail fail on different held-out images: fused with equal
    /// weights (`vpr-eval --model student+raw`) they reach R@1 0.424 over all 250 queries and
    /// 0.654 over the 156 distinguishable ones (student alone 0.388 / 0.609, raw 0.276 / 0.417).
    #[test]
    fn the_student_fused_with_the_thumbnail_beats_both_on_held_out_nordland() {
        use flowloop::place_recognition::{
            Describer, FusedDescriber, RawDescriptor, evaluate_recall,
        };
        let (db, q, student) = held_out_nordland_and_student();
        let fused = FusedDescriber::new(vec![
            (Box::new(student) as Box<dyn Describer>, 1.0),
            (Box::new(RawDescriptor::default()), 1.0),
        ])
        .expect("fusion");
        let r = evaluate_recall(&fused, &db, &q, 1).expect("fused");
        assert_eq!(r.model, "student+raw");
        assert!((r.recall_at_1 - 0.424).abs() < 0.0125, "{r:?}");
        let d = r.distinguishable_recall.expect("156 queries");
        assert!((d[0] - 0.654).abs() < 0.02, "{r:?}");
        assert!(d[0] >= 0.62, "{r:?}");
    }

    #[test]
    fn triple_head_descriptors_are_unit_vectors_of_the_configured_size() {
        use flowloop::place_recognition::learned::TripleHeadDescriber;
        let d = TripleHeadDescriber::shipped().expect("embedded weights");
        let imgs: Vec<FrameImage> = (0..3u32)
            .map(|k| {
                FrameImage::Rgb(image::RgbImage::from_fn(64, 32, move |x, y| {
                    image::Rgb([
                        (x * 3 + k * 40) as u8,
                        (y * 5) as u8,
                        ((x + y + k) % 255) as u8,
                    ])
                }))
            })
            .collect();
        let v = d.describe_batch(&imgs).expect("describe");
        assert_eq!(v.len(), 3);
        for x in &v {
            assert_eq!(x.len(), d.dim());
            let n: f32 = x.iter().map(|a| a * a).sum::<f32>().sqrt();
            assert!((n - 1.0).abs() < 1e-4, "{n}");
        }
        // One image alone gives the same descriptor as in the batch.
        let one = d.describe(&imgs[1]).expect("one");
        let diff = one
            .iter()
            .zip(&v[1])
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(diff < 1e-5, "{diff}");
        let net = flowloop::heads::DualTaskNet::from_safetensors_bytes(
            flowloop::odometry::TINY_WEIGHTS,
            std::path::Path::new("tiny"),
            None,
            &Device::Cpu,
        )
        .expect("net");
        assert!(TripleHeadDescriber::new(net, 100, 96).is_err());
    }

    #[test]
    fn weights_round_trip_gives_identical_descriptors() {
        let t = TeacherSet::new(&tiny_teacher(), 2, 9).expect("teachers");
        let dir = crate::common::tempdir();
        let path = dir.path().join("teachers.safetensors");
        save_weights(&t.varmap, &["teacher0", "teacher1"], &tiny_teacher(), &path).expect("save");
        let (cfg, nets) = load_networks(&path).expect("load");
        assert_eq!(cfg, tiny_teacher());
        assert_eq!(nets.len(), 2);
        let x = images(2, 10);
        for (i, (name, net)) in nets.iter().enumerate() {
            assert_eq!(name, &format!("teacher{i}"));
            let a = t.nets[i].forward(&x).unwrap().descriptor;
            let b = net.forward(&x).unwrap().descriptor;
            // Loaded tensors are constants and run candle's fused layer norm; trained variables
            // run the differentiable composite: equal up to rounding.
            let d = (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-6, "{d}");
        }
        let describer = LearnedDescriber::new(nets[0].1.clone(), "teacher0");
        let img = flowloop::input::FrameImage::Rgb(image::RgbImage::from_fn(128, 64, |x, y| {
            image::Rgb([(x * 2) as u8, (y * 3) as u8, ((x + y) % 255) as u8])
        }));
        let d = describer.describe(&img).expect("describe");
        assert_eq!(d.len(), tiny_teacher().descriptor_dim());
        // Not a weight file: the error names it.
        let bogus = dir.path().join("bogus.safetensors");
        std::fs::write(&bogus, b"not safetensors").unwrap();
        let e = load_networks(&bogus).expect_err("bogus");
        assert!(e.to_string().contains("bogus.safetensors"), "{e}");
    }
}

/// Loop closure on the synthetic `loop` route driven twice (two laps through the same city, the
/// second with another wobble seed, so every place is revisited from a slightly different pose).
/// Keyframes are fed directly from ground truth with a simulated odometry drift: the local scale
/// grows 0.1% per keyframe and the heading drifts 0.02° per keyframe, so the closer sees
/// consistent local maps whose scale differs between the laps.
mod synthetic_loop {
    use super::*;
    use flowloop::geometry::Vec3;
    use flowloop::place_recognition::{
        DescriptorLoopCloser, KeyframeInfo, LoopCloser, LoopCloserParams, LoopClosure, LoopReport,
        LoopTruth, evaluate_loops,
    };
    use flowloop_synth::{SynthConfig, SynthSequence, TrajectoryKind, World};
    use std::sync::Arc;

    pub(super) struct Run {
        pub report: LoopReport,
        pub loops: Vec<LoopClosure>,
        /// Candidates verification rejected, and the closer's counters.
        pub rejected: Vec<flowloop::place_recognition::RejectedCandidate>,
        pub stats: flowloop::place_recognition::CloserStats,
        /// Frame index -> (ground truth, local scale).
        pub truth: std::collections::HashMap<FrameIndex, (Se3, f64)>,
        pub memory_per_keyframe: f64,
    }

    /// Two laps of `frames` frames, keyframes every `stride` frames.
    pub(super) fn run(
        frames: usize,
        stride: usize,
        width: u32,
        height: u32,
        mut closer: DescriptorLoopCloser,
    ) -> Run {
        let world = Arc::new(World::new(0));
        let laps: Vec<SynthSequence> = [0u64, 1]
            .iter()
            .map(|&seed| {
                let config = SynthConfig {
                    trajectory: TrajectoryKind::Loop,
                    frames,
                    width,
                    height,
                    seed,
                    ..SynthConfig::default()
                };
                SynthSequence::with_world(&config, world.clone()).expect("sequence")
            })
            .collect();
        let k = *laps[0].intrinsics_ref();
        let mut loops = Vec::new();
        let mut rejected = Vec::new();
        let mut keyframes = Vec::new();
        let mut truth = std::collections::HashMap::new();
        let mut pose = Se3::identity();
        let mut prev_gt: Option<Se3> = None;
        let mut kf = 0;
        for (lap, seq) in laps.iter().enumerate() {
            for i in (0..frames - 1).step_by(stride) {
                let mut f = seq.frame(i).expect("frame").to_frame(k);
                let gt = seq.poses()[i];
                f.index += lap * frames;
                f.timestamp += (lap * frames) as f64 / 10.0;
                let s = 1.0 + 0.001 * kf as f64;
                pose = match prev_gt {
                    None => gt,
                    Some(p) => {
                        let rel = p.inverse() * gt;
                        let yaw = Quat::from_axis_angle(&Vec3::y_axis(), 0.02f64.to_radians());
                        pose * Se3::new(yaw * rel.rotation, rel.translation * s)
                    }
                };
                prev_gt = Some(gt);
                let info = KeyframeInfo {
                    id: KeyframeId(kf),
                    frame_index: f.index,
                    timestamp: f.timestamp,
                    world_from_cam: pose,
                    local_scale: 1.0,
                };
                loops.extend(closer.process_keyframe(&info, &f).expect("keyframe"));
                rejected.extend(closer.take_rejected());
                assert!(closer.take_rejected().is_empty(), "take_rejected empties");
                keyframes.push((f.index, gt));
                truth.insert(f.index, (gt, s));
                kf += 1;
            }
        }
        let t = LoopTruth {
            max_distance: 3.0,
            max_angle_deg: 25.0,
            min_gap_frames: 100,
        };
        let report = evaluate_loops(&loops, &keyframes, &t, 1.0);
        eprintln!("closer stats: {:?}", closer.stats());
        Run {
            report,
            loops,
            rejected,
            stats: closer.stats().clone(),
            truth,
            memory_per_keyframe: closer.memory_bytes() as f64 / kf as f64,
        }
    }

    #[test]
    fn loops_are_correct_and_measure_the_scale_drift() {
        check(
            "raw+orb",
            run(
                200,
                8,
                320,
                240,
                DescriptorLoopCloser::raw(LoopCloserParams::default()),
            ),
        );
    }

    #[cfg(feature = "learned")]
    #[test]
    #[ignore = "the same with the shipped student (about 40 s in debug)"]
    fn student_loops_are_correct_and_measure_the_scale_drift() {
        let closer =
            DescriptorLoopCloser::student(None, LoopCloserParams::default()).expect("student");
        check("student+orb", run(200, 8, 320, 240, closer));
    }

    fn check(label: &str, r: Run) {
        let mut t_err = Vec::new();
        let mut scale_err = Vec::new();
        for l in &r.loops {
            let (gq, sq) = r.truth[&l.query];
            let (gm, sm) = r.truth[&l.matched];
            // X_m = s R X_q + t in local units (metres times s_k): s = s_m / s_q, t = s_m t_gt.
            let expect = sm / sq;
            scale_err.push((l.matched_from_query.scale / expect - 1.0).abs());
            let gt_t = (gm.inverse() * gq).translation;
            t_err.push((l.matched_from_query.translation / sm - gt_t).norm());
            eprintln!(
                "  loop {} -> {}: score {:.3} inliers {} scale {:.4} (expected {expect:.4}), translation error {:.3} m",
                l.query,
                l.matched,
                l.score,
                l.inliers,
                l.matched_from_query.scale,
                t_err.last().copied().unwrap_or(f64::NAN)
            );
        }
        eprintln!(
            "synthetic loop x2 ({label}, GT-driven keyframes): accepted {} correct {} precision {:.3} recall {}/{} = {:.3}, rotation error median {:.3} max {:.3} deg, translation error median {:.3} max {:.3} m, scale error median {:.3} max {:.3}, memory {:.0} B/keyframe",
            r.report.accepted,
            r.report.correct,
            r.report.precision.unwrap_or(f64::NAN),
            r.report.found,
            r.report.findable,
            r.report.recall.unwrap_or(f64::NAN),
            LoopReport::median(&r.report.rotation_errors_deg),
            LoopReport::max(&r.report.rotation_errors_deg),
            LoopReport::median(&t_err),
            LoopReport::max(&t_err),
            LoopReport::median(&scale_err),
            LoopReport::max(&scale_err),
            r.memory_per_keyframe
        );
        assert!(r.report.findable >= 10, "{:?}", r.report);
        assert_eq!(r.report.precision, Some(1.0), "{:?}", r.report);
        assert!(r.report.recall >= Some(0.3), "{:?}", r.report);
        // Every verified candidate was accepted or reported as rejected, with its stage.
        let st = &r.stats;
        assert!(!r.rejected.is_empty(), "{st:?}");
        assert_eq!(st.candidates, st.accepted + r.rejected.len(), "{st:?}");
        let by_stage = |stage: &str| {
            r.rejected
                .iter()
                .filter(|c| c.reason.stage() == stage)
                .count()
        };
        assert_eq!(
            [
                st.rejected_matches,
                st.rejected_essential,
                st.rejected_points,
                st.rejected_rotation
            ],
            ["matches", "essential", "points", "rotation"].map(by_stage),
            "{st:?}"
        );
        for c in &r.rejected {
            // Never a recent keyframe (10 keyframes of 8 frames at least), and a reason in words.
            assert!(c.matched + 80 <= c.query, "{c}");
            assert!(
                !c.reason.to_string().is_empty()
                    && c.to_string().contains(&format!("frame {}", c.query)),
                "{c}"
            );
        }
        // Measured with 1,500 ORB keypoints (the default): 19 of 25 revisits closed, rotation
        // error median 0.11 deg, max 1.07 deg (with 2,000: 21 of 25, median 0.12, max 0.74 deg).
        assert!(
            LoopReport::median(&r.report.rotation_errors_deg) < 0.3
                && LoopReport::max(&r.report.rotation_errors_deg) < 1.5,
            "{:?}",
            r.report
        );
        // Rotation and translation direction come from the 5-point fit; the translation length
        // and the relative scale from noisy two-view local maps (their information says so).
        assert!(LoopReport::median(&t_err) < 3.0, "{t_err:?}");
        // Measured: median 0.07 before the renderer's texture update, 0.10 after it.
        assert!(LoopReport::median(&scale_err) < 0.15, "{scale_err:?}");
        // 1,500 ORB keypoints (56 B each) and the 2,048-d raw descriptor.
        assert!(
            r.memory_per_keyframe < 100_000.0,
            "{}",
            r.memory_per_keyframe
        );
    }
}

/// The closer inside the pipeline on the sequence `flowloop run synth` renders (trajectory
/// `loop`, one lap that ends 0.35 m beside its start): geometric odometry, the keyframe policy and
/// the Sim(3) graph backend, exactly as `flowloop run` builds them, plus the loop closer.
mod pipeline_loop {
    use super::*;
    use flowloop::input::FrameSource;
    use flowloop::pipeline::{Sim3GraphBackend, SlamBuilder, SlamConfig};
    use flowloop::place_recognition::{
        DescriptorLoopCloser, LoopCloser, LoopCloserParams, LoopClosure, LoopReport, LoopTruth,
        evaluate_loops,
    };
    use flowloop_synth::{SynthConfig, SynthSequence, TrajectoryKind};
    use std::sync::{Arc, Mutex};

    /// Lets the test inspect the closer after the pipeline consumed it.
    struct Shared(Arc<Mutex<DescriptorLoopCloser>>);

    impl LoopCloser for Shared {
        fn name(&self) -> &'static str {
            "shared"
        }
        fn process_keyframe(
            &mut self,
            keyframe: &flowloop::place_recognition::KeyframeInfo,
            frame: &flowloop::input::Frame,
        ) -> Result<Vec<LoopClosure>, PlaceError> {
            self.0
                .lock()
                .expect("lock")
                .process_keyframe(keyframe, frame)
        }
    }

    pub(super) struct PipelineRun {
        pub report: LoopReport,
        pub loops: Vec<LoopClosure>,
        /// Angle between estimated and true translation directions of each correct loop, degrees.
        pub direction_errors_deg: Vec<f64>,
        pub keyframes: usize,
        pub closer_bytes_per_keyframe: f64,
    }

    /// Truth of the one-lap sequence: centres within 10 m, optical axes within 25°, at least
    /// 100 frames apart.
    pub(super) const TRUTH: LoopTruth = LoopTruth {
        max_distance: 10.0,
        max_angle_deg: 25.0,
        min_gap_frames: 100,
    };

    pub(super) fn run(
        frames: usize,
        width: u32,
        height: u32,
        gt_scale: bool,
        closer: DescriptorLoopCloser,
    ) -> PipelineRun {
        let closer = Shared(Arc::new(Mutex::new(closer)));
        let config = SynthConfig {
            trajectory: TrajectoryKind::Loop,
            frames,
            width,
            height,
            ..SynthConfig::default()
        };
        let source = SynthSequence::new(&config).expect("sequence");
        assert!(source.len_hint() == Some(frames));
        let slam_config = SlamConfig {
            ground_truth_scale: gt_scale,
            ..SlamConfig::default()
        };
        // The closer is moved into the pipeline; its memory is measured on a probe afterwards.
        let mut slam = SlamBuilder::new(slam_config)
            .loop_closer(Box::new(Shared(closer.0.clone())))
            .graph_backend(Box::new(Sim3GraphBackend::default()))
            .build()
            .expect("pipeline");
        let mut keyframes = Vec::new();
        for f in source {
            let f = f.expect("frame");
            let out = slam.process(&f).expect("process");
            if out.is_keyframe {
                keyframes.push((out.index, out.ground_truth.expect("ground truth")));
            }
        }
        let result = slam.finish();
        let loops = result.loop_closures;
        let c = closer.0.lock().expect("lock");
        let closer_bytes_per_keyframe = c.memory_bytes() as f64 / keyframes.len() as f64;
        eprintln!("closer stats: {:?}", c.stats());
        if std::env::var_os("FLOWLOOP_DEBUG_LOOPS").is_some() {
            let db = c.database();
            for (qi, (fq, pq)) in keyframes.iter().enumerate() {
                for (mi, (fm, pm)) in keyframes[..qi].iter().enumerate() {
                    let d = (pq.translation - pm.translation).norm();
                    if *fq - *fm < TRUTH.min_gap_frames || d > 25.0 {
                        continue;
                    }
                    let q = db.descriptor(qi).expect("descriptor");
                    let rank = db
                        .rank_all(q)
                        .iter()
                        .filter(|m| m.id + 10 <= qi)
                        .position(|m| m.id == mi);
                    let v = verify_pair(
                        c.features(KeyframeId(qi)).expect("features"),
                        c.features(KeyframeId(mi)).expect("features"),
                        &VerifyParams::default(),
                    );
                    eprintln!(
                        "pair {fq} -> {fm}: {d:.2} m, rank {rank:?}, points {} / {}, verify {:?}",
                        c.features(KeyframeId(qi)).expect("f").point_count(),
                        c.features(KeyframeId(mi)).expect("f").point_count(),
                        v.map(|v| (v.inliers, v.sim3_inliers, v.matched_from_query.scale))
                    );
                }
            }
        }
        drop(c);
        let gt: std::collections::HashMap<FrameIndex, Se3> = keyframes.iter().copied().collect();
        let metres = 1.0;
        let report = evaluate_loops(&loops, &keyframes, &TRUTH, metres);
        let mut direction_errors_deg = Vec::new();
        for l in &loops {
            let rel = gt[&l.matched].inverse() * gt[&l.query];
            let (a, b) = (l.matched_from_query.translation, rel.translation);
            if a.norm() > 1e-9 && b.norm() > 1e-9 {
                let c = (a.dot(&b) / (a.norm() * b.norm())).clamp(-1.0, 1.0);
                direction_errors_deg.push(c.acos().to_degrees());
            }
        }
        PipelineRun {
            report,
            loops,
            direction_errors_deg,
            keyframes: keyframes.len(),
            closer_bytes_per_keyframe,
        }
    }

    pub(super) fn print(label: &str, r: &PipelineRun) {
        let rep = &r.report;
        eprintln!(
            "{label}: {} keyframes, accepted {} correct {} precision {:.3} recall {}/{} = {:.3}; rotation error median {:.3} max {:.3} deg; translation error median {:.3} max {:.3} m; direction error median {:.2} max {:.2} deg; scales {:?}",
            r.keyframes,
            rep.accepted,
            rep.correct,
            rep.precision.unwrap_or(f64::NAN),
            rep.found,
            rep.findable,
            rep.recall.unwrap_or(f64::NAN),
            LoopReport::median(&rep.rotation_errors_deg),
            LoopReport::max(&rep.rotation_errors_deg),
            LoopReport::median(&rep.translation_errors_m),
            LoopReport::max(&rep.translation_errors_m),
            LoopReport::median(&r.direction_errors_deg),
            LoopReport::max(&r.direction_errors_deg),
            rep.scales,
        );
        for l in &r.loops {
            eprintln!(
                "  loop {} -> {}: score {:.3} inliers {} s {:.4} t {:?}",
                l.query,
                l.matched,
                l.score,
                l.inliers,
                l.matched_from_query.scale,
                l.matched_from_query.translation.as_slice()
            );
        }
    }

    fn check(label: &str, r: &PipelineRun) {
        print(label, r);
        eprintln!(
            "  closer memory {:.0} B/keyframe",
            r.closer_bytes_per_keyframe
        );
        // One lap: the only revisit keyframes are the last three or four (which keyframes the
        // odometry makes there decides), 1-5 m beside the start and up to 23 degrees off it;
        // the corners see the same facades from across a block and must not close. Measured
        // (release, without ground-truth scale): 3 of 3 closed with either closer since the
        // own LK kernel (commit e84b6cd); 4 of 4 before it, two of them by the nearby
        // candidates (`LoopCloserParams::nearby_candidates`) that appearance ranks below the
        // top 5, and 2 of 4 without those. The issue's bar: at least 3 closed, all correct.
        assert!(r.report.findable >= 3, "{:?}", r.report);
        assert!(r.report.found >= 3, "{:?}", r.report);
        assert!(r.report.found + 1 >= r.report.findable, "{:?}", r.report);
        assert_eq!(r.report.precision, Some(1.0), "{:?}", r.report);
        // About 2,250 ORB keypoints at 640x480 (56 B each) and the descriptor.
        assert!(
            r.closer_bytes_per_keyframe < 140_000.0,
            "{}",
            r.closer_bytes_per_keyframe
        );
    }

    #[test]
    #[ignore = "renders and tracks 300 frames at 640x480 (several minutes in debug)"]
    fn run_synth_loop_raw_closer() {
        let closer = DescriptorLoopCloser::raw(LoopCloserParams::default());
        check(
            "run synth loop 300 x 640x480, raw+orb",
            &run(300, 640, 480, false, closer),
        );
    }

    #[cfg(feature = "learned")]
    #[test]
    #[ignore = "renders and tracks 300 frames at 640x480 (several minutes in debug)"]
    fn run_synth_loop_student_closer() {
        let closer =
            DescriptorLoopCloser::student(None, LoopCloserParams::default()).expect("student");
        check(
            "run synth loop 300 x 640x480, student+orb",
            &run(300, 640, 480, false, closer),
        );
    }
}
