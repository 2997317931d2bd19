//! `auv cpm`: the collision prediction model on one situation (JSON on stdin).

use super::common::print_json;
use anyhow::{bail, Context, Result};
use auv_plugins::cpm::{evaluate, CpmCase, CpmParams, DistanceMode};
use auv_plugins::geometry::v3;
use auv_schemas::Action;
use clap::Args;
use serde::Deserialize;
use serde_json::json;
use std::io::Read;

#[derive(Args)]
#[command(after_help = r#"Input (stdin):
  {"auv": [x,y,z], "action": 0-5, "r_auv": 0.5, "distance": "surface"|"centre",
   "obstacles": [{"prev": [x,y,z], "cur": [x,y,z], "half_extents": [hx,hy,hz]}],
   "m": 30, "gamma": 0.95}
Output:
  {"obstacles": [{"g": float, "rating": "A"|"B"|"C"|"D"}], "r2": float}"#)]
pub struct CpmArgs {}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Case {
    auv: [f64; 3],
    action: u8,
    #[serde(default = "default_r")]
    r_auv: f64,
    #[serde(default = "default_distance")]
    distance: DistanceMode,
    obstacles: Vec<Obstacle>,
    m: Option<u32>,
    gamma: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Obstacle {
    prev: [f64; 3],
    cur: [f64; 3],
    half_extents: [f64; 3],
}

fn default_r() -> f64 {
    0.5
}
fn default_distance() -> DistanceMode {
    DistanceMode::Surface
}

pub fn run(_: CpmArgs) -> Result<()> {
    let mut input = String::new();
    std::io::stdin()
        .read_to_string(&mut input)
        .context("reading the case from stdin")?;
    let case: Case =
        serde_json::from_str(&input).context("parsing the CPM case (see `auv cpm --help`)")?;
    let Some(action) = Action::from_index(case.action) else {
        bail!("action {} is not one of 0..=5", case.action);
    };
    let defaults = CpmParams::default();
    let params = CpmParams {
        m: case.m.unwrap_or(defaults.m),
        gamma: case.gamma.unwrap_or(defaults.gamma),
        distance: case.distance,
        auv_radius: case.r_auv,
        ..defaults
    };
    if let Err(e) = params.validate() {
        bail!("invalid CPM parameters: {e}");
    }
    let mut cases = Vec::with_capacity(case.obstacles.len());
    for (i, o) in case.obstacles.iter().enumerate() {
        if !o
            .prev
            .iter()
            .chain(&o.cur)
            .chain(&o.half_extents)
            .all(|x| x.is_finite())
        {
            bail!("obstacles[{i}]: coordinates must be finite");
        }
        if o.half_extents.iter().any(|h| *h < 0.0) {
            bail!("obstacles[{i}].half_extents must be >= 0");
        }
        cases.push(CpmCase {
            prev: v3(o.prev),
            cur: v3(o.cur),
            half_extents: v3(o.half_extents),
        });
    }
    if !case.auv.iter().all(|x| x.is_finite()) {
        bail!("auv position must be finite");
    }
    let results = evaluate(&params, &v3(case.auv), action, &cases);
    let r2 = auv_plugins::reward::RewardParams::default()
        .r2(&results.iter().map(|r| r.1).collect::<Vec<_>>());
    let obstacles: Vec<_> = results
        .iter()
        .map(|(g, r)| json!({"g": g, "rating": r.as_str()}))
        .collect();
    print_json(&json!({"obstacles": obstacles, "r2": r2}))
}
