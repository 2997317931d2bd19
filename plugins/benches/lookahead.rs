//! cpm-lookahead's plan for one tick: the planner beside the plain search it must agree with
//! (`plan_reference`), in the same run, on two ticks of the dense scene's kind:
//! - `open`: fourteen 2 m cubes spread along the path, a plan that ends at the horizon;
//! - `wall`: a moving plate across the path besides, whose detour needs more than the default
//!   budget of expansions, so the search runs to its end and gives up.

use auv_plugins::geometry::{metres_from_lattice, V3};
use auv_plugins::lookahead::{plan_reference, LookaheadParams, Planner, Track};
use auv_plugins::scene::Scene;
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let scene = Scene::load("dense").expect("the dense scene");
    let start = metres_from_lattice(scene.start);
    let cubes: Vec<Track> = (0..14)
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
    let mut walled = cubes.clone();
    walled.push(Track {
        center: start + V3::new(0.0, 2.5, 0.0),
        velocity: V3::new(0.0, 0.02, 0.0),
        half_extents: V3::new(8.0, 0.3, 7.0),
    });
    let params = LookaheadParams::default();
    let mut planner = Planner::default();
    assert!(planner
        .plan(&scene, scene.start, &cubes, 0x3f, &params)
        .is_some());
    assert!(planner
        .plan(&scene, scene.start, &walled, 0x3f, &params)
        .is_none());
    for (name, tracks) in [("open", &cubes), ("wall", &walled)] {
        let mut g = c.benchmark_group(format!("lookahead_tick_{name}"));
        assert_eq!(
            planner.plan(&scene, scene.start, tracks, 0x3f, &params),
            plan_reference(&scene, scene.start, tracks, 0x3f, &params),
        );
        g.bench_function("planner", |b| {
            b.iter(|| planner.plan(&scene, black_box(scene.start), tracks, 0x3f, &params))
        });
        g.bench_function("plain_search", |b| {
            b.iter(|| plan_reference(&scene, black_box(scene.start), tracks, 0x3f, &params))
        });
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
