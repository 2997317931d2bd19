//! `auv scene list|show`.

use super::common::print_json;
use anyhow::Result;
use auv_plugins::geometry::arr;
use auv_plugins::obstacles::Obstacles;
use auv_plugins::scene::{Motion, Scene};
use auv_schemas::Stamp;
use clap::{Args, Subcommand};
use serde_json::{json, Value};

#[derive(Subcommand)]
pub enum SceneCommand {
    /// List the built-in scenes.
    List {
        #[arg(long)]
        json: bool,
    },
    /// Show a scene's world and its obstacles' initial state for a seed.
    Show(ShowArgs),
}

#[derive(Args)]
pub struct ShowArgs {
    /// Built-in scene name or scene file path.
    pub name: String,
    /// Episode seed (random centres, shuttle phases).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Shuttles start at their first end point.
    #[arg(long)]
    pub fixed_phase: bool,
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: SceneCommand) -> Result<()> {
    match cmd {
        SceneCommand::List { json } => {
            let scenes: Vec<Scene> = Scene::builtin_names()
                .map(Scene::load)
                .collect::<Result<_, _>>()?;
            if json {
                let v: Vec<Value> = scenes
                    .iter()
                    .map(|s| json!({"name": s.name, "description": s.description}))
                    .collect();
                print_json(&v)
            } else {
                for s in &scenes {
                    println!("{:<14} {}", s.name, s.description);
                }
                Ok(())
            }
        }
        SceneCommand::Show(a) => show(a),
    }
}

fn show(a: ShowArgs) -> Result<()> {
    let mut scene = Scene::load(&a.name)?;
    scene.fixed_phase |= a.fixed_phase;
    let truth = Obstacles::new(&scene).reset(Stamp::default(), a.seed);
    let obstacles: Vec<Value> = truth
        .obstacles
        .iter()
        .enumerate()
        .map(|(i, o)| {
            let motion = match scene.obstacles.get(i).map(|s| s.motion) {
                Some(Motion::Static) => json!({"kind": "static"}),
                Some(Motion::Shuttle { from, to, speed }) => {
                    json!({"kind": "shuttle", "from": arr(&from), "to": arr(&to), "speed": speed, "velocity": o.velocity})
                }
                Some(Motion::Bounce { velocity, region }) => {
                    json!({"kind": "bounce", "velocity": arr(&velocity), "region": {"min": arr(&region.min), "max": arr(&region.max)}})
                }
                // Drawn from the scene's [random] section.
                None => json!({"kind": "bounce", "velocity": o.velocity,
                               "region": {"min": arr(&scene.world.min), "max": arr(&scene.world.max)}}),
            };
            json!({"center": o.center, "half_extents": o.half_extents, "motion": motion})
        })
        .collect();
    let v = json!({
        "name": scene.name,
        "description": scene.description,
        "bounds": {"min": arr(&scene.world.min), "max": arr(&scene.world.max)},
        "start": arr(&scene.start_m()),
        "target": arr(&scene.target_m()),
        "auv_radius": scene.auv_radius,
        "step_limit": scene.step_limit,
        "min_steps": scene.min_steps(),
        "fixed_phase": scene.fixed_phase,
        "seed": a.seed,
        "obstacles": obstacles,
    });
    if a.json {
        print_json(&v)
    } else {
        println!("{}", serde_json::to_string_pretty(&v)?);
        Ok(())
    }
}
