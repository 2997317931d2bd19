//! cpm-lookahead's plan per tick on the dense scene's obstacles, beside one action-conditioned
//! CPM evaluation of the same tracks (what `cpm-greedy` pays per tick) in the same run.

use auv_plugins::cpm::{auv_step, CpmParams, Predictor};
use auv_plugins::geometry::{metres_from_lattice, V3};
use auv_plugins::lookahead::{LookaheadParams, Planner, Track};
use auv_plugins::scene::Scene;
use auv_schemas::Action;
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let scene = Scene::load("dense").expect("the dense scene");
    // Fourteen 2 m cubes spread along the path as the scene draws them, moving as at some tick.
    let start = metres_from_lattice(scene.start);
    let tracks: Vec<Track> = (0..14)
        .map(|i| {
            let f = i as f64;
            Track {
                center: start
                    + V3::new(6.0 * (f * 1.3).sin(), 3.0 + 3.0 * f, 3.0 * (f * 0.9).cos()),
                velocity: V3::new(0.1 * (f * 0.7).cos(), -0.1 * (f * 0.3).sin(), 0.05),
                half_extents: V3::repeat(1.0),
            }
        })
        .collect();
    let params = LookaheadParams::default();
    let mut planner = Planner::default();
    let mut g = c.benchmark_group("dense_tick");
    g.bench_function("lookahead_plan", |b| {
        b.iter(|| planner.plan(&scene, black_box(scene.start), &tracks, 0x3f, &params))
    });
    let predictor = Predictor::new(CpmParams::default());
    let auv = metres_from_lattice(scene.start);
    g.bench_function("cpm_action_g_baseline", |b| {
        b.iter(|| {
            Action::ALL
                .iter()
                .map(|&a| {
                    tracks
                        .iter()
                        .map(|t| {
                            predictor.g(
                                black_box(&auv),
                                &auv_step(Some(a)),
                                &t.center,
                                &t.velocity,
                                &t.half_extents,
                            )
                        })
                        .fold(f64::INFINITY, f64::min)
                })
                .sum::<f64>()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
