//! Place-classifier costs of the continual-learning experiment (paper C: "MLP training required
//! tens of seconds, query sample generation about 25 ms per sample").
//!
//! * `train_step/flowloop` — twenty AdamW steps of the hand-written MLP (batch 128, 100 -> 4096 ->
//!   100), against `train_step/candle` — the same twenty steps with candle autograd and
//!   `candle_nn::AdamW` (feature `learned`), the baseline the module replaced.
//! * `query/entropy_pool` — generating and answering 2048 sparse-RRF queries (k = 10).
//!
//! Run: `cargo bench --bench continual`; the ratio of the two `train_step` lines is the speed-up.

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use flowloop_continual::mlp::PlaceMlp;
use flowloop_continual::{Batch, BlackBox, reciprocal_rank, uniform_l1};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

const D: usize = 100;
const H: usize = 4096;
const C: usize = 100;
const B: usize = 128;

fn data() -> (Batch, Batch) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut x = Batch::empty(D);
    let mut t = Batch::empty(C);
    for _ in 0..B {
        let r = reciprocal_rank(&uniform_l1(D, &mut rng), 10);
        let mut p = vec![0.0; C];
        p[flowloop_continual::batch::argmax(&r)] = 1.0;
        x.push(&r).unwrap();
        t.push(&p).unwrap();
    }
    (x, t)
}

fn bench_train(c: &mut Criterion) {
    let (x, t) = data();
    let mut g = c.benchmark_group("train_step");
    g.sample_size(10);
    let cfg = flowloop_continual::mlp::MlpConfig {
        hidden: H,
        epochs: 0,
        min_steps: 20,
        batch: B,
        ..Default::default()
    };
    // Twenty steps of the hand-written MLP (plus one fresh initialisation).
    g.bench_function("flowloop", |b| {
        b.iter(|| black_box(PlaceMlp::train_distill(&x, &t, &cfg, 1).unwrap()))
    });
    #[cfg(feature = "learned")]
    {
        use candle_core::{D as Dim, Device, Tensor, Var};
        use candle_nn::Optimizer;
        let dev = Device::Cpu;
        let w1 = Var::from_tensor(&Tensor::randn(0f32, 0.1, (H, D), &dev).unwrap()).unwrap();
        let b1 =
            Var::from_tensor(&Tensor::zeros(H, candle_core::DType::F32, &dev).unwrap()).unwrap();
        let w2 = Var::from_tensor(&Tensor::randn(0f32, 0.01, (C, H), &dev).unwrap()).unwrap();
        let b2 =
            Var::from_tensor(&Tensor::zeros(C, candle_core::DType::F32, &dev).unwrap()).unwrap();
        let mut opt = candle_nn::AdamW::new(
            vec![w1.clone(), b1.clone(), w2.clone(), b2.clone()],
            Default::default(),
        )
        .unwrap();
        let xt = Tensor::from_slice(x.as_slice(), (B, D), &dev).unwrap();
        let tt = Tensor::from_slice(t.as_slice(), (B, C), &dev).unwrap();
        let l1 = candle_nn::Linear::new(w1.as_tensor().clone(), Some(b1.as_tensor().clone()));
        let l2 = candle_nn::Linear::new(w2.as_tensor().clone(), Some(b2.as_tensor().clone()));
        g.bench_function("candle", |b| {
            b.iter(|| {
                for _ in 0..20 {
                    use candle_nn::Module;
                    let h = l1.forward(&xt).unwrap().relu().unwrap();
                    let z = l2.forward(&h).unwrap();
                    let lp = candle_nn::ops::log_softmax(&z, Dim::Minus1).unwrap();
                    let loss = (&tt * lp)
                        .unwrap()
                        .sum(Dim::Minus1)
                        .unwrap()
                        .mean_all()
                        .unwrap();
                    opt.backward_step(&loss.neg().unwrap()).unwrap();
                }
            })
        });
    }
    g.finish();
}

fn bench_query(c: &mut Criterion) {
    let m = PlaceMlp::new(D, H, C, 3).unwrap();
    let mut g = c.benchmark_group("query");
    g.sample_size(10);
    g.bench_function("entropy_pool", |b| {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        b.iter(|| {
            let mut q = Batch::empty(D);
            for _ in 0..2048 {
                q.push(&reciprocal_rank(&uniform_l1(D, &mut rng), 10))
                    .unwrap();
            }
            black_box(m.query(&q).unwrap())
        })
    });
    g.finish();
}

criterion_group!(benches, bench_train, bench_query);
criterion_main!(benches);
