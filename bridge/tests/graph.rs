//! The tick graph as data: the tracker joins it as a seventh node and changes no result; a
//! graph drives every host the same way.

use auv_bridge::eval::{Policy, ScriptedPolicy};
use auv_bridge::{InProcessEnv, Sim, SimConfig, VecEnv};
use auv_plugins::cpm::Tracker;
use auv_plugins::graph::{from_world, Graph};
use auv_plugins::policy::ScriptedKind;
use auv_plugins::scene::Scene;
use auv_plugins::sonar::SonarConfig;
use auv_schemas::{Action, CpmRatings, ObservationMsg, RewardMsg, Tracks};
use std::sync::Arc;

fn filtered(scene: &str) -> SimConfig {
    let mut c = SimConfig::new(Scene::load(scene).unwrap());
    c.sonar = SonarConfig::realistic();
    c.cpm.tracker = Tracker::FILTERED;
    c.cpm.action_conditioned = true;
    c
}

/// The world's graph with the CPM filtering its own frames (no tracker node): how the
/// alpha-beta CPM ran before the tracker became a plugin.
fn cpm_filters_its_frames(world: &SimConfig) -> Graph {
    let g = from_world(world);
    let nodes = g
        .nodes()
        .iter()
        .filter(|n| n.name != "tracker")
        .map(|n| {
            if n.name == "cpm" {
                auv_plugins::cpm::node(
                    world.cpm_as_run(),
                    false,
                    world.scene.world,
                    world.scene.walls().ok(),
                )
            } else {
                n.clone()
            }
        })
        .collect();
    Graph::new(nodes).unwrap()
}

#[test]
fn the_tracker_plugin_gives_the_ratings_rewards_and_observations_of_the_filtering_cpm() {
    for scene in ["dense", "random"] {
        let world = filtered(scene);
        let with = Arc::new(from_world(&world));
        let without = Arc::new(cpm_filters_its_frames(&world));
        assert_eq!(with.nodes().len(), 7);
        assert_eq!(without.nodes().len(), 6);
        let mut a = Sim::from_graph(with.clone(), 0).unwrap();
        let mut b = Sim::from_graph(without, 0).unwrap();
        let mut policy = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &world, 1).unwrap();
        let mut env = InProcessEnv::new(world.clone(), 1);
        let mut compared = 0;
        let mut coasting = 0;
        for (episode, seed) in [3u64, 4].into_iter().enumerate() {
            env.reset_one(0, seed).unwrap();
            policy.begin(0, seed);
            a.reset(episode as u64, seed);
            b.reset(episode as u64, seed);
            let mut act = [0u8];
            for _ in 0..400 {
                policy.act(env.batch(), &mut act);
                env.step(&act).unwrap();
                let action = Action::from_index(act[0]).unwrap();
                let (ta, tb) = (a.step(action).clone(), b.step(action).clone());
                assert_eq!(ta.get::<CpmRatings>(), tb.get::<CpmRatings>());
                assert_eq!(ta.get::<RewardMsg>(), tb.get::<RewardMsg>());
                assert_eq!(ta.get::<ObservationMsg>(), tb.get::<ObservationMsg>());
                // The in-process env walks the same graph as `a`.
                assert_eq!(env.last_tick(0), Some(&ta));
                let tracks = ta
                    .get::<Tracks>()
                    .expect("the tracker publishes every tick");
                coasting += tracks
                    .tracks
                    .iter()
                    .filter(|t| t.frames_since_seen > 0)
                    .count();
                compared += 1;
                if env.batch().done(0) {
                    break;
                }
            }
        }
        assert!(compared > 100, "{scene}: {compared} ticks");
        // The realistic sonar misses detections: some tracks coast, and the CPM skips them.
        assert!(coasting > 0, "{scene}: no track ever coasted");
    }
}

#[test]
fn a_world_without_a_tracker_has_the_six_plugins_of_the_paper() {
    let world = SimConfig::new(Scene::load("multi-dynamic").unwrap());
    let sim = Sim::new(&world, 0);
    assert_eq!(
        sim.graph().names(),
        [
            "vehicle",
            "obstacles",
            "sonar",
            "cpm",
            "reward",
            "observation"
        ]
    );
}

/// A plugin of your own that fails: the tick is an error naming the node, not a panic.
#[test]
fn a_failing_plugin_is_an_error_naming_its_node() {
    use auv_plugins::plugin::{Inputs, NodeSpec, Plugin, PluginError, Port};
    use auv_schemas::{AnyMessage, Pose, Stamp};

    #[derive(Clone)]
    struct Picky;
    impl Plugin for Picky {
        fn step(
            &mut self,
            _stamp: Stamp,
            i: &Inputs,
            _out: &mut Option<AnyMessage>,
        ) -> Result<(), PluginError> {
            // Asks its pose input for the wrong type.
            i.get::<RewardMsg>(0).map(|_| ())
        }
    }
    let world = SimConfig::new(Scene::load("corridor").unwrap());
    let node = NodeSpec::new(
        "picky",
        vec![Port::of::<Pose>()],
        Port::on::<Pose>("picky/pose"),
        || Box::new(Picky),
    );
    let graph = Arc::new(from_world(&world).with(node).unwrap());
    let mut sim = Sim::from_graph(graph, 0).unwrap();
    let e = sim.try_reset(0, 1).unwrap_err().to_string();
    assert!(e.contains("picky") && e.contains("vehicle/pose"), "{e}");
    // Without a reward the graph cannot serve the environment interface.
    let no_reward: Vec<_> = from_world(&world)
        .nodes()
        .iter()
        .filter(|n| n.name != "reward")
        .cloned()
        .collect();
    let e = Sim::from_graph(Arc::new(Graph::new(no_reward).unwrap()), 0).unwrap_err();
    assert!(e.to_string().contains("RewardMsg"), "{e}");
}

/// With `coasting_in_action_g`, the tracks the tracker coasts lower the action-conditioned G,
/// the same with the tracker as a node of its own or inside the CPM; the ratings stay on
/// what the frame holds.
#[test]
fn coasting_tracks_reach_the_action_g_in_both_graphs() {
    let plain = filtered("dense");
    let mut coast = plain.clone();
    coast.cpm.coasting_in_action_g = true;
    let mut sims = [
        Sim::from_graph(Arc::new(from_world(&plain)), 0).unwrap(),
        Sim::from_graph(Arc::new(from_world(&coast)), 0).unwrap(),
        Sim::from_graph(Arc::new(cpm_filters_its_frames(&coast)), 0).unwrap(),
    ];
    let mut policy = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &plain, 1).unwrap();
    let mut env = InProcessEnv::new(plain.clone(), 1);
    let (mut coasting_ticks, mut lowered) = (0, 0);
    for (episode, seed) in [3u64, 4].into_iter().enumerate() {
        env.reset_one(0, seed).unwrap();
        policy.begin(0, seed);
        for s in &mut sims {
            s.reset(episode as u64, seed);
        }
        let mut act = [0u8];
        for _ in 0..400 {
            policy.act(env.batch(), &mut act);
            env.step(&act).unwrap();
            let action = Action::from_index(act[0]).unwrap();
            let ticks: Vec<_> = sims.iter_mut().map(|s| s.step(action).clone()).collect();
            let r: Vec<&CpmRatings> = ticks
                .iter()
                .map(|t| t.get::<CpmRatings>().unwrap())
                .collect();
            assert_eq!(
                r[1], r[2],
                "the tracker node and the CPM's own filter agree"
            );
            assert_eq!(r[0].ratings, r[1].ratings, "the ratings follow the frame");
            let (g0, g1) = (r[0].action_g.unwrap(), r[1].action_g.unwrap());
            assert!(g1.iter().zip(&g0).all(|(c, p)| c <= p), "{g1:?} vs {g0:?}");
            let coasts = ticks[0]
                .get::<Tracks>()
                .unwrap()
                .tracks
                .iter()
                .any(|t| t.frames_since_seen > 0);
            if coasts {
                coasting_ticks += 1;
            } else {
                assert_eq!(g0, g1, "nothing coasts, nothing changes");
            }
            lowered += (g1 != g0) as u32;
            if env.batch().done(0) {
                break;
            }
        }
    }
    assert!(coasting_ticks > 0, "no track ever coasted");
    assert!(lowered > 0, "coasting tracks never lowered a move's G");
    eprintln!("{coasting_ticks} ticks with coasting tracks, {lowered} with a lower G");
}
