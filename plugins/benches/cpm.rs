//! CPM roll-out speed: the fast squared-distance roll-out against the literal eq 11-14 with
//! parry3d distances, and the contact guard's check beside them, on the same cases in the same
//! run.

use auv_plugins::cpm::{auv_step, CpmParams, Guard, Predictor};
use auv_plugins::geometry::V3;
use auv_schemas::Action;
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;

fn cases() -> Vec<(V3, V3, V3, V3)> {
    // (auv, step, obstacle centre, velocity): near, crossing, and far obstacles.
    let mut out = Vec::new();
    for i in 0..64 {
        let f = i as f64;
        out.push((
            V3::new(0.0, 0.0, 6.0),
            auv_step(Action::from_index((i % 6) as u8)),
            V3::new(
                (f * 0.37).sin() * 8.0,
                2.0 + (f * 0.23) % 13.0,
                6.0 + (f * 0.51).cos() * 4.0,
            ),
            V3::new(0.1 * (f * 0.7).cos(), -0.05 * (f * 0.3).sin(), 0.02),
        ));
    }
    out
}

fn bench(c: &mut Criterion) {
    let p = Predictor::new(CpmParams::default());
    let half = V3::repeat(1.0);
    let cases = cases();
    let mut g = c.benchmark_group("cpm_rollout_64_cases");
    g.bench_function("fast", |b| {
        b.iter(|| {
            cases
                .iter()
                .map(|(a, s, o, v)| p.g(black_box(a), s, o, v, &half))
                .sum::<f64>()
        })
    });
    // What the guard adds per move and track, on top of the fast roll-out.
    let guard = Guard::new(8, 0.2);
    g.bench_function("guard_8_steps", |b| {
        b.iter(|| {
            cases
                .iter()
                .filter(|(a, s, o, v)| p.contact(&guard, black_box(a), s, o, v, &half))
                .count()
        })
    });
    g.bench_function("parry3d_reference", |b| {
        b.iter(|| {
            cases
                .iter()
                .map(|(a, s, o, v)| p.g_reference(black_box(a), s, o, v, &half))
                .sum::<f64>()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
