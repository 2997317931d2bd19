//! CPM roll-out speed: the fast squared-distance roll-out against the literal eq 11-14 with
//! parry3d distances, and the contact guard's check beside them, on the same cases in the same
//! run. Then a whole action-conditioned CPM tick with the guard, without and with its escape
//! search, where every move is guarded and in open water.

use auv_plugins::cpm::{auv_step, Cpm, CpmParams, Guard, Predictor};
use auv_plugins::geometry::{Aabb, V3};
use auv_schemas::{Action, Detection, Pose, SonarFrame, Stamp};
use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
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

/// A frame at `tick` of cubes (half-extent 1 m) at `centres` moving at `velocities`.
fn frame(tick: u32, cubes: &[(V3, V3)]) -> SonarFrame {
    SonarFrame {
        stamp: Stamp::new(0, 0, tick),
        origin: [0.0, 0.0, 6.0],
        detections: cubes
            .iter()
            .enumerate()
            .map(|(i, (c, v))| {
                let p = c + v * tick as f64;
                Detection {
                    track: i as u32,
                    center: [p.x, p.y, p.z],
                    half_extents: [1.0; 3],
                }
            })
            .collect(),
    }
}

fn bench_tick(c: &mut Criterion) {
    let pose = Pose {
        stamp: Stamp::new(0, 0, 1),
        lattice: [0, 0, 30],
        position: [0.0, 0.0, 6.0],
        last_action: None,
    };
    let world = Aabb {
        min: V3::new(-9.0, -2.0, 0.0),
        max: V3::new(9.0, 53.0, 14.0),
    };
    // Trapped: a cube rising under the vehicle faster than it climbs. Open: 14 cubes 3 to 14 m
    // off, none near enough to guard a move.
    let trapped = vec![(V3::new(0.0, 0.0, 3.6), V3::new(0.0, 0.0, 0.3))];
    let open: Vec<(V3, V3)> = (0..14)
        .map(|i| {
            let f = i as f64;
            (
                V3::new(
                    (f * 0.9).sin() * 7.0,
                    4.0 + f * 0.8,
                    6.0 + (f * 0.6).cos() * 4.0,
                ),
                V3::new(0.1 * (f * 0.7).cos(), -0.1 * (f * 0.3).sin(), 0.05),
            )
        })
        .collect();
    let mut g = c.benchmark_group("cpm_tick_guard");
    for (scene, cubes) in [("trapped", &trapped), ("open_14", &open)] {
        for escape in [false, true] {
            let mut guard = Guard::new(8, 0.2);
            guard.escape = escape;
            let mut cpm = Cpm::new(CpmParams {
                action_conditioned: true,
                guard: Some(guard),
                ..CpmParams::default()
            })
            .within(world, Some(world));
            cpm.step(&pose, &frame(0, cubes));
            let next = frame(1, cubes);
            let name = format!("{scene}/{}", if escape { "escape" } else { "guard" });
            g.bench_function(name, |b| {
                b.iter_batched(
                    || cpm.clone(),
                    |mut cpm| cpm.step(black_box(&pose), &next),
                    BatchSize::SmallInput,
                )
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench, bench_tick);
criterion_main!(benches);
