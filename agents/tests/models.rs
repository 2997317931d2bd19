//! The shipped models load and still perform as published (docs/RESULTS.md) on held-out seeds.

use std::path::Path;

#[test]
fn shipped_multi_dynamic_model_loads_and_clears_held_out_episodes() {
    let ck =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/cpm-lstm-ppo-plus_multi-dynamic");
    // Seeds disjoint from the published 1000-episode evaluation (base 1000003) and from training.
    let (summary, results) = auv_agents::cli::eval_checkpoint(
        &ck,
        Some("multi-dynamic"),
        100,
        7_000_001,
        8,
        false,
        false,
    )
    .expect("the shipped checkpoint loads");
    assert_eq!(results.len(), 100);
    // Published: 1000/1000 at efficiency 1.45 (these 100 seeds: 100/100 at 1.44); allow a
    // little for other seeds.
    assert!(summary.success >= 97, "{summary:?}");
    let eff = summary.path_efficiency.expect("successes");
    assert!(eff < 1.6, "path efficiency {eff}");
}
