//! Continual multi-robot place learning (paper C): black-box teachers, the reciprocal-rank
//! transform, entropy selection, grid classes, the embedding, and determinism of the experiment.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use flowloop::input::FrameImage;
use flowloop_continual::embedding::{ClassProbabilityMap, GradientHistogram, ImageDescriptor};
use flowloop_continual::sessions::{PlaceDataset, Session, SessionSet};
use flowloop_continual::{
    Access, Batch, BlackBox, ContinualError, FnBlackBox, GridPartition, QueryLog, SamplerConfig,
    Strategy, entropy, lowest_entropy, reciprocal_rank, reconstruct, uniform_l1,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Mutex;

const TOL: f32 = 1e-6;

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

// ---------------------------------------------------------------------------------------------
// Black box
// ---------------------------------------------------------------------------------------------

/// The trait body declares exactly one method, `query`, and no supertrait but `Send + Sync`
/// (no `Any`, so no downcast back to the model). A method such as `parameters()` or
/// `training_data()` added to the trait fails this test. The compile-fail doctests in
/// `crates/flowloop-continual/src/blackbox.rs` show the same from the caller's side (`cargo test --doc`).
#[test]
fn black_box_trait_offers_only_queries() {
    let src = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("crates/flowloop-continual/src/blackbox.rs"),
    )
    .unwrap();
    let start = src.find("pub trait BlackBox").expect("trait declaration");
    let header_end = start + src[start..].find('{').unwrap();
    assert_eq!(
        src[start..header_end].trim(),
        "pub trait BlackBox: Send + Sync",
        "the trait must not gain supertraits"
    );
    let mut depth = 0;
    let mut end = header_end;
    for (i, ch) in src[header_end..].char_indices() {
        match ch {
            '{' => depth += 1,
            '}' => {
                depth -= 1;
                if depth == 0 {
                    end = header_end + i;
                    break;
                }
            }
            _ => {}
        }
    }
    let body = &src[header_end..end];
    let code: String = body
        .lines()
        .filter(|l| !l.trim_start().starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n");
    assert_eq!(code.matches("fn ").count(), 1, "trait body:\n{code}");
    assert!(code.contains("fn query(&self, inputs: &Batch) -> Result<Batch, ContinualError>"));
    assert!(!code.contains("type "), "no associated types: {code}");
    assert!(!code.contains("const "), "no associated constants: {code}");
}

/// A teacher that is nothing but a rule (zero parameters, zero training data): the class is the
/// top-ranked entry of the RRF input. A student that only holds `&dyn BlackBox` learns it from
/// pseudo samples alone, and the log counts queries and transferred samples exactly.
#[test]
fn a_parameterless_black_box_teaches_through_queries_only() {
    use flowloop_continual::mlp::{MlpConfig, PlaceMlp};
    let c = 12;
    let rule = FnBlackBox::new(move |x: &[f32]| {
        let top = flowloop_continual::batch::argmax(x);
        let mut p = vec![0.02 / (c - 1) as f32; c];
        p[top] = 0.98;
        p
    });
    fn student_side(
        teacher: &dyn BlackBox,
        classes: &[usize],
        c: usize,
    ) -> (flowloop_continual::PseudoSet, usize, usize) {
        let log = QueryLog::new(teacher);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let cfg = SamplerConfig {
            k: 4,
            ..Default::default()
        };
        let set = reconstruct(
            Strategy::ReciprocalRank,
            &log,
            classes,
            8,
            Access::default(),
            &cfg,
            c,
            c,
            &mut rng,
        )
        .unwrap();
        log.record_transfer(set.len());
        (set, log.queries(), log.transferred())
    }
    let classes: Vec<usize> = (0..c).collect();
    let (set, queries, sent) = student_side(&rule, &classes, c);
    assert_eq!(sent, 8 * c, "transfer cost = N per class");
    assert_eq!(set.len(), 8 * c);
    assert!(queries >= sent, "{queries} queries for {sent} samples");
    // Every kept sample's target is the teacher's answer to its input.
    for (x, t) in set.inputs.iter().zip(set.targets.iter()) {
        let answer = rule.query(&Batch::new(c, x.to_vec()).unwrap()).unwrap();
        assert!(close(answer.row(0), t, TOL));
    }
    let cfg = MlpConfig {
        hidden: 64,
        epochs: 60,
        min_steps: 0,
        batch: 16,
        lr: 3e-3,
        weight_decay: 0.0,
    };
    let (student, _) = PlaceMlp::train_distill(&set.inputs, &set.targets, &cfg, 1).unwrap();
    // Fresh RRF inputs: the student reproduces the rule.
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut x = Batch::empty(c);
    let mut y = Vec::new();
    for _ in 0..300 {
        let r = reciprocal_rank(&uniform_l1(c, &mut rng), 4);
        y.push(flowloop_continual::batch::argmax(&r));
        x.push(&r).unwrap();
    }
    let acc = student.top1(&x, &y).unwrap();
    assert!(
        acc > 0.9,
        "student top-1 {acc} on the rule it learned by queries"
    );
}

/// A black box answering with the wrong number of classes is reported, not trusted.
#[test]
fn malformed_answers_are_rejected() {
    let bad = FnBlackBox::new(|_x: &[f32]| vec![1.0, 0.0]);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let err = reconstruct(
        Strategy::Uniform,
        &bad,
        &[0, 1, 2],
        2,
        Access::default(),
        &SamplerConfig::default(),
        5,
        3,
        &mut rng,
    )
    .unwrap_err();
    assert!(matches!(err, ContinualError::Shape(_)), "{err}");
}

// ---------------------------------------------------------------------------------------------
// Reciprocal rank, uniform sampling, entropy
// ---------------------------------------------------------------------------------------------

#[test]
fn reciprocal_rank_matches_hand_computed_examples() {
    // Ranks of [0.1, 0.4, 0.2, 0.3] are [4, 1, 3, 2].
    let x = [0.1, 0.4, 0.2, 0.3];
    assert!(close(
        &reciprocal_rank(&x, 10),
        &[0.25, 1.0, 1.0 / 3.0, 0.5],
        TOL
    ));
    assert!(close(&reciprocal_rank(&x, 2), &[0.0, 1.0, 0.0, 0.5], TOL));
    assert!(close(&reciprocal_rank(&x, 0), &[0.0; 4], TOL));
    // Ties rank by index; NaN ranks last.
    assert!(close(
        &reciprocal_rank(&[0.5, 0.5, 0.1], 3),
        &[1.0, 0.5, 1.0 / 3.0],
        TOL
    ));
    assert!(close(
        &reciprocal_rank(&[f32::NAN, 0.2, 0.7], 3),
        &[1.0 / 3.0, 0.5, 1.0],
        TOL
    ));
    // The transform depends on order only.
    let y: Vec<f32> = x.iter().map(|v| 3.0 * v + 7.0).collect();
    assert_eq!(reciprocal_rank(&x, 3), reciprocal_rank(&y, 3));
}

#[test]
fn rr_samples_are_sparse_k_hot_and_us_samples_are_l1_normalised() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..50 {
        let u = uniform_l1(100, &mut rng);
        assert!(u.iter().all(|&v| v >= 0.0));
        assert!((u.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        let r = reciprocal_rank(&u, 10);
        let mut nz: Vec<f32> = r.iter().copied().filter(|&v| v != 0.0).collect();
        nz.sort_by(|a, b| b.total_cmp(a));
        let expect: Vec<f32> = (1..=10).map(|j| 1.0 / j as f32).collect();
        assert!(close(&nz, &expect, TOL), "{nz:?}");
    }
}

#[test]
fn entropy_and_lowest_entropy_selection_match_hand_computed_values() {
    assert!((entropy(&[0.5, 0.5]) - std::f32::consts::LN_2).abs() < 1e-6);
    assert!(entropy(&[1.0, 0.0, 0.0]).abs() < 1e-9);
    assert!((entropy(&[0.25; 4]) - 4f32.ln()).abs() < 1e-6);
    // -(0.9 ln 0.9 + 0.1 ln 0.1) = 0.325083
    assert!((entropy(&[0.9, 0.1]) - 0.325_083).abs() < 1e-5);
    let p = Batch::new(2, vec![0.5, 0.5, 1.0, 0.0, 0.9, 0.1, 0.5, 0.5, 0.7, 0.3]).unwrap();
    // Entropies: 0.693, 0, 0.325, 0.693, 0.611.
    assert_eq!(lowest_entropy(&p, 2), vec![1, 2]);
    assert_eq!(lowest_entropy(&p, 4), vec![1, 2, 4, 0]);
    assert_eq!(lowest_entropy(&p, 9), vec![1, 2, 4, 0, 3]);
}

/// Records every query and answer crossing it.
struct Recorder<'a> {
    inner: &'a dyn BlackBox,
    seen: Mutex<Vec<(Vec<f32>, Vec<f32>)>>,
}

impl BlackBox for Recorder<'_> {
    fn query(&self, inputs: &Batch) -> Result<Batch, ContinualError> {
        let out = self.inner.query(inputs)?;
        let mut seen = self.seen.lock().unwrap();
        for (x, p) in inputs.iter().zip(out.iter()) {
            seen.push((x.to_vec(), p.to_vec()));
        }
        Ok(out)
    }
}

fn softmax_teacher() -> impl BlackBox {
    // P(y|x) = softmax(W x), W fixed by hand: 3 classes over 6 inputs.
    let w = [
        [4.0, 1.0, -2.0, 0.5, 0.0, -1.0],
        [-1.0, 3.0, 2.0, -2.0, 1.0, 0.0],
        [0.0, -2.0, 1.0, 3.0, -1.0, 2.5],
    ];
    FnBlackBox::new(move |x: &[f32]| {
        let z: Vec<f32> = w
            .iter()
            .map(|r| r.iter().zip(x).map(|(a, b)| a * b).sum())
            .collect();
        let m = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = z.iter().map(|v| (v - m).exp()).collect();
        let s: f32 = e.iter().sum();
        e.into_iter().map(|v| v / s).collect()
    })
}

/// Entropy keeps, per class, the `N` lowest-entropy candidates among the RR candidates the model
/// assigned to that class, recomputed here from the recorded queries.
#[test]
fn entropy_strategy_keeps_the_lowest_entropy_candidates_of_each_class() {
    let teacher = softmax_teacher();
    let rec = Recorder {
        inner: &teacher,
        seen: Mutex::new(Vec::new()),
    };
    let cfg = SamplerConfig {
        k: 3,
        entropy_pool: 10,
        chunk: 7,
        ..Default::default()
    };
    let n = 2;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let set = reconstruct(
        Strategy::Entropy,
        &rec,
        &[0, 1, 2],
        n,
        Access::default(),
        &cfg,
        6,
        3,
        &mut rng,
    )
    .unwrap();
    let seen = rec.seen.into_inner().unwrap();
    assert_eq!(seen.len(), 10 * n * 3, "pool = entropy_pool x N x classes");
    assert_eq!(set.len(), n * 3);
    for c in 0..3 {
        let mut bin: Vec<&(Vec<f32>, Vec<f32>)> = seen
            .iter()
            .filter(|(_, p)| flowloop_continual::batch::argmax(p) == c)
            .collect();
        assert!(
            bin.len() >= n,
            "class {c} has only {} candidates",
            bin.len()
        );
        bin.sort_by(|a, b| entropy(&a.1).total_cmp(&entropy(&b.1)));
        let chosen: Vec<&[f32]> = set
            .classes
            .iter()
            .zip(set.inputs.iter())
            .filter(|(k, _)| **k == c)
            .map(|(_, x)| x)
            .collect();
        assert_eq!(chosen.len(), n);
        for (want, got) in bin.iter().take(n).zip(&chosen) {
            assert!(
                close(&want.0, got, 0.0),
                "class {c}: {:?} vs {got:?}",
                want.0
            );
        }
        // Every chosen sample is at least as confident as every candidate left in its bin.
        let worst_kept = chosen
            .iter()
            .map(|x| {
                entropy(
                    teacher
                        .query(&Batch::new(6, x.to_vec()).unwrap())
                        .unwrap()
                        .row(0),
                )
            })
            .fold(0.0f32, f32::max);
        for rest in bin.iter().skip(n) {
            assert!(entropy(&rest.1) >= worst_kept - 1e-7);
        }
    }
}

#[test]
fn replay_prior_and_mixup_use_only_the_access_they_are_given() {
    let teacher = softmax_teacher();
    let cfg = SamplerConfig {
        k: 3,
        ..Default::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for s in [Strategy::Replay, Strategy::Mixup, Strategy::Prior] {
        let err = reconstruct(
            s,
            &teacher,
            &[0],
            2,
            Access::default(),
            &cfg,
            6,
            3,
            &mut rng,
        )
        .unwrap_err();
        assert!(
            matches!(err, ContinualError::InvalidConfig(_)),
            "{s}: {err}"
        );
    }
    let x = Batch::new(
        6,
        vec![1.0, 0.5, 0.0, 0.0, 0.0, 0.33, 0.0, 1.0, 0.5, 0.0, 0.33, 0.0],
    )
    .unwrap();
    let mem = flowloop_continual::Memory::retain(&x, &[0, 1], 5, &mut rng).unwrap();
    let access = Access {
        memory: Some(&mem),
        prior_pool: None,
    };
    let replay = reconstruct(
        Strategy::Replay,
        &teacher,
        &[0, 1],
        3,
        access,
        &cfg,
        6,
        3,
        &mut rng,
    )
    .unwrap();
    // Only one real sample per class exists: Replay sends what it has.
    assert_eq!(replay.len(), 2);
    assert!(replay.replayed.iter().all(|&r| r));
    let mix = reconstruct(
        Strategy::Mixup,
        &teacher,
        &[0, 1],
        3,
        access,
        &cfg,
        6,
        3,
        &mut rng,
    )
    .unwrap();
    // R = 1 replayed plus N - R = 2 generated per class.
    assert_eq!(mix.len(), 6);
    assert_eq!(mix.replayed.iter().filter(|&&r| r).count(), 2);
}

// ---------------------------------------------------------------------------------------------
// Grid classes and embedding
// ---------------------------------------------------------------------------------------------

#[test]
fn grid_partition_classes_and_centres() {
    let g = GridPartition::new([0.0, 0.0], [10.0, 20.0], 10, 10).unwrap();
    assert_eq!(g.num_classes(), 100);
    assert_eq!(g.class_of([0.0, 0.0]), Some(0));
    assert_eq!(g.class_of([9.99, 0.0]), Some(9));
    assert_eq!(g.class_of([10.0, 20.0]), Some(99));
    assert_eq!(g.class_of([5.5, 4.2]), Some(25));
    assert_eq!(g.class_of([-0.01, 3.0]), None);
    assert_eq!(g.class_of([f64::NAN, 3.0]), None);
    let c = g.center(25).unwrap();
    assert!((c[0] - 5.5).abs() < 1e-12 && (c[1] - 5.0).abs() < 1e-12);
    let cover =
        GridPartition::covering([[1.0, 2.0], [3.0, -4.0], [2.0, 0.0]].iter(), 2, 2).unwrap();
    assert_eq!(cover.min, [1.0, -4.0]);
    assert_eq!(cover.max, [3.0, 2.0]);
    assert!(GridPartition::new([0.0, 0.0], [0.0, 1.0], 10, 10).is_err());
}

#[test]
fn class_probability_map_ranks_by_best_match_per_class() {
    let refs = Batch::new(2, vec![1.0, 0.0, 0.0, 1.0, 0.6, 0.8]).unwrap();
    let cpm = ClassProbabilityMap::new(&refs, &[0, 1, 1], 3, 2).unwrap();
    let q = Batch::new(2, vec![0.8, 0.6]).unwrap();
    // s0 = 0.8, s1 = max(0.6, 0.96) = 0.96, s2 = -inf (never visited).
    let s = cpm.scores(&q).unwrap();
    assert!(close(&s.row(0)[..2], &[0.8, 0.96], 1e-6));
    assert_eq!(s.row(0)[2], f32::NEG_INFINITY);
    assert!(close(cpm.embed(&q).unwrap().row(0), &[0.5, 1.0, 0.0], TOL));
    assert_eq!(cpm.covered_classes(), vec![0, 1]);
}

#[test]
fn gradient_histogram_sees_orientation_and_ignores_brightness() {
    let d = GradientHistogram::default();
    assert_eq!(d.dim(), 384);
    // Vertical stripes: horizontal gradients only, i.e. orientation 0, shared by bins 7 and 0.
    let stripes = image::GrayImage::from_fn(128, 96, |x, _| {
        image::Luma([if (x / 8) % 2 == 0 { 40 } else { 200 }])
    });
    let v = d.describe(&FrameImage::Gray(stripes.clone())).unwrap();
    assert!((v.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
    let mut edge = 0.0;
    let mut total = 0.0;
    for cell in v.chunks(8) {
        let e: f32 = cell.iter().map(|x| x * x).sum();
        edge += cell[0] * cell[0] + cell[7] * cell[7];
        total += e;
    }
    assert!(edge / total > 0.9, "orientation energy {}", edge / total);
    // Halving the brightness changes the descriptor by little (cosine > 0.99).
    let dim = image::GrayImage::from_fn(128, 96, |x, y| {
        image::Luma([stripes.get_pixel(x, y).0[0] / 2])
    });
    let w = d.describe(&FrameImage::Gray(dim)).unwrap();
    let cos: f32 = v.iter().zip(&w).map(|(a, b)| a * b).sum();
    assert!(cos > 0.99, "cosine {cos}");
    assert!(
        d.describe(&FrameImage::Gray(image::GrayImage::new(0, 0)))
            .is_err()
    );
}

#[test]
fn place_recognition_describers_plug_in_as_image_descriptors() {
    use flowloop::place_recognition::{Describer, PlaceError, RawDescriptor};
    use flowloop_continual::embedding::PlaceDescriber;
    let raw = RawDescriptor {
        width: 16,
        height: 8,
    };
    let d = PlaceDescriber::new(raw);
    assert_eq!(d.name(), "place-raw-128");
    assert_eq!(d.dim(), 128);
    let img = FrameImage::Gray(image::GrayImage::from_fn(64, 32, |x, y| {
        image::Luma([((3 * x + 5 * y) % 256) as u8])
    }));
    // The adapter passes the place-recognition descriptor through unchanged.
    assert_eq!(d.describe(&img).unwrap(), raw.describe(&img).unwrap());
    let empty = FrameImage::Gray(image::GrayImage::new(0, 0));
    assert!(matches!(
        d.describe(&empty),
        Err(ContinualError::Place(PlaceError::BadFrame { .. }))
    ));
    // A describer that breaks its own dimension is caught.
    struct Liar;
    impl Describer for Liar {
        fn name(&self) -> &str {
            "liar"
        }
        fn dim(&self) -> usize {
            4
        }
        fn describe(&self, _: &FrameImage) -> Result<Vec<f32>, PlaceError> {
            Ok(vec![1.0; 3])
        }
    }
    let l = PlaceDescriber::with_name(Liar, "liar-v1");
    assert_eq!(l.name(), "liar-v1");
    assert!(matches!(l.describe(&img), Err(ContinualError::Shape(_))));
}

// ---------------------------------------------------------------------------------------------
// Experiment determinism on a small feature-space world
// ---------------------------------------------------------------------------------------------

/// Sessions of a 4 x 4-cell world: each class has a random unit prototype descriptor; a session
/// sees a random half of the classes, with a per-session appearance shift and per-frame noise.
fn toy_sessions(seed: u64) -> SessionSet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dim = 24;
    let protos: Vec<Vec<f32>> = (0..16)
        .map(|_| {
            let mut v: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            flowloop_continual::embedding::l2_normalise(&mut v);
            v
        })
        .collect();
    let session = |name: &str, classes: &[usize], frames_per_class: usize, rng: &mut ChaCha8Rng| {
        let shift: Vec<f32> = (0..dim).map(|_| rng.random_range(-0.15..0.15)).collect();
        let mut d = Batch::empty(dim);
        let mut pos = Vec::new();
        for &c in classes {
            for _ in 0..frames_per_class {
                let row: Vec<f32> = (0..dim)
                    .map(|k| protos[c][k] + shift[k] + rng.random_range(-0.25..0.25))
                    .collect();
                d.push(&row).unwrap();
                let (cx, cz) = ((c % 4) as f64, (c / 4) as f64);
                pos.push([
                    10.0 * (cx + rng.random_range(0.05..0.95)),
                    10.0 * (cz + rng.random_range(0.05..0.95)),
                ]);
            }
        }
        Session {
            name: name.into(),
            condition: "toy".into(),
            descriptors: d,
            positions: pos,
        }
    };
    let all: Vec<usize> = (0..16).collect();
    let embedding = session("emb", &all, 3, &mut rng);
    let test = session("test", &all, 4, &mut rng);
    let train = (0..6)
        .map(|i| {
            let mut c = all.clone();
            use rand::seq::SliceRandom;
            c.shuffle(&mut rng);
            c.truncate(8);
            session(&format!("s{i}"), &c, 6, &mut rng)
        })
        .collect();
    SessionSet {
        embedding,
        test,
        train,
    }
}

fn toy_config(seed: u64) -> flowloop_continual::experiment::ExperimentConfig {
    use flowloop_continual::experiment::ExperimentConfig;
    use flowloop_continual::mlp::MlpConfig;
    ExperimentConfig {
        strategies: vec![Strategy::Entropy, Strategy::Replay],
        scenarios: 2,
        teachers: 2,
        classes: 4,
        samples: vec![4],
        seed,
        session_stride: 2,
        min_class_frames: 3,
        replay_budget: None,
        mlp: MlpConfig {
            hidden: 64,
            epochs: 40,
            min_steps: 40,
            batch: 16,
            lr: 3e-3,
            weight_decay: 1e-4,
        },
        sampler: SamplerConfig {
            k: 5,
            ..Default::default()
        },
    }
}

#[test]
fn experiment_is_deterministic_from_its_seed_and_learns_from_teachers() {
    use flowloop_continual::experiment::run_experiment;
    let data = PlaceDataset::build(&toy_sessions(4), 4, 5).unwrap();
    assert_eq!(data.num_classes(), 16);
    assert_eq!(data.input_dim(), 16);
    let a = run_experiment(&data, &toy_config(7), &mut |_| {}).unwrap();
    let b = run_experiment(&data, &toy_config(7), &mut |_| {}).unwrap();
    assert_eq!(a.strategies, b.strategies, "same seed, same results");
    assert_eq!(a.scenarios, b.scenarios);
    let c = run_experiment(&data, &toy_config(8), &mut |_| {}).unwrap();
    assert_ne!(a.scenarios, c.scenarios, "another seed draws other classes");
    for (name, r) in &a.strategies {
        let stages = &r.top1_by_stage[&4];
        assert_eq!(stages.len(), 3);
        // Two teachers with 4 classes each add up to 8 more classes than the student's 4:
        // accuracy over the 16-class test session must rise.
        assert!(
            stages[2] > stages[0] + 0.1,
            "{name}: top-1 by stage {stages:?}"
        );
        assert!(r.forgetting[&4].is_finite());
    }
    for sc in &a.scenarios {
        // The toy test session shows every one of the 16 classes 4 times: the ceiling is the
        // share of classes some robot knows.
        let known: std::collections::BTreeSet<usize> =
            sc.classes.iter().flatten().copied().collect();
        assert!((sc.known_fraction - known.len() as f64 / 16.0).abs() < 1e-12);
        // Joint training on all robots' data knows every robot's classes at once.
        assert!(
            sc.joint_top1 > sc.top1[0] + 0.1 && sc.joint_top1 <= sc.known_fraction + 1e-12,
            "joint {} vs student {} and ceiling {}",
            sc.joint_top1,
            sc.top1[0],
            sc.known_fraction
        );
    }
    let mean_student = a.scenarios.iter().map(|s| s.top1[0]).sum::<f64>() / 2.0;
    assert!((a.reference.student_top1 - mean_student).abs() < 1e-12);
    // Entropy sends exactly N per teacher class: 4 x 4 x 2 teachers.
    assert_eq!(a.strategies["entropy"].transfer_cost[&4], 32.0);
    // Replay sends what teachers retained: at most N per class.
    assert!(a.strategies["replay"].transfer_cost[&4] <= 32.0);
}

#[test]
fn session_cache_round_trips_and_checks_its_key() {
    let dir = common::tempdir();
    let set = toy_sessions(1);
    set.save(dir.path(), "key-1").unwrap();
    let back = SessionSet::load(dir.path(), "key-1").unwrap().unwrap();
    assert_eq!(back.train.len(), set.train.len());
    assert_eq!(back.test.descriptors, set.test.descriptors);
    for (a, b) in back.test.positions.iter().zip(&set.test.positions) {
        assert!((a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4);
    }
    assert!(SessionSet::load(dir.path(), "key-2").unwrap().is_none());
}

#[test]
fn plot_draws_series_legends_and_text() {
    use flowloop::eval::plot::{Panel, Series, render_panels, write_panels};
    let panel = Panel {
        title: "t".into(),
        x_label: "n".into(),
        y_label: "top-1".into(),
        log_x: true,
        x_ticks: vec![1.0, 10.0],
        series: vec![Series {
            label: "rr".into(),
            color: [200, 10, 10],
            points: vec![(1.0, 0.1), (10.0, 0.3)],
        }],
    };
    let img = render_panels(&[panel.clone(), panel.clone()], 300, 200).unwrap();
    assert_eq!(img.dimensions(), (600, 200));
    let red = |img: &image::RgbImage, x0: u32, x1: u32| {
        img.enumerate_pixels()
            .filter(|(x, _, p)| (x0..x1).contains(x) && p.0 == [200, 10, 10])
            .count()
    };
    // Each panel: a 2-px line across most of the plot, two 7x7 markers and a legend swatch.
    for (x0, x1) in [(0, 300), (300, 600)] {
        assert!(
            red(&img, x0, x1) > 2 * 150 + 2 * 49,
            "{} series pixels",
            red(&img, x0, x1)
        );
    }
    // Text (title, tick labels, axis labels, legend) is drawn with the embedded font.
    let dark = img.pixels().filter(|p| p.0.iter().all(|&c| c < 80)).count();
    assert!(dark > 300, "{dark} dark pixels");
    // SVG by the extension: the same panels as vector paths and text elements.
    let dir = common::tempdir();
    let svg = dir.path().join("plot.svg");
    write_panels(&svg, &[panel], 300, 200).unwrap();
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(
        text.starts_with("<svg") && text.contains("<text") && text.contains("top-1"),
        "{}",
        &text[..200]
    );
}
