//! The tick graph as data: which plugins run, and which channel feeds which.
//!
//! A [`Graph`] is a list of [`NodeSpec`]s in an order where every node's inputs are produced
//! by an earlier node or by the master (`control`, `action`). [`from_world`] builds the
//! graph of a [`WorldConfig`]; it is the one place that names the plugins. The in-process
//! simulation, the bus master and every plugin peer walk the same graph, so a plugin is added
//! by adding a node here, not by editing a host.
//!
//! ```text
//! control, action ─▶ vehicle ─pose─────────────┬──────────────────────────────────┬─────────┐
//! control ─────────▶ obstacles ─truth─┬─▶ sonar ─frame─┬─▶ [tracker ─tracks─▶] cpm ─ratings─┴▶ reward
//!                                     │                 └──────────────────────────────────────▶ observation
//!                                     └──────────────────────────────────────────────────────▶ reward
//! ```
//!
//! The tracker is in the graph when the world's CPM asks for an alpha-beta tracker
//! (`cpm.tracker`); the CPM then reads `tracker/tracks` instead of `sonar/frame`.

use crate::plugin::NodeSpec;
use crate::world::WorldConfig;
use auv_schemas::{keys, ActionMsg, Control, Message};

/// Channels the master publishes.
pub const MASTER_CHANNELS: [&str; 2] = [keys::CONTROL, keys::ACTION];

/// Why a list of nodes is not a graph.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GraphError {
    #[error("two nodes are named `{0}`")]
    DuplicateNode(String),
    #[error("`{first}` and `{second}` both publish `{channel}`")]
    DuplicateOutput {
        channel: String,
        first: String,
        second: String,
    },
    #[error("`{node}` reads `{channel}`, which no earlier node and not the master publishes")]
    UnknownInput { node: String, channel: String },
    #[error("`{node}` reads `{channel}` as {wanted}, but `{producer}` publishes {found} there")]
    WrongKind {
        node: String,
        channel: String,
        producer: String,
        wanted: &'static str,
        found: &'static str,
    },
    #[error("no node is named `{0}` (nodes: {1})")]
    UnknownNode(String, String),
}

/// The plugins of a tick, in an order that respects their inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct Graph {
    nodes: Vec<NodeSpec>,
}

impl Graph {
    /// Checks names, outputs and inputs (each produced earlier, with the type read).
    pub fn new(nodes: Vec<NodeSpec>) -> Result<Self, GraphError> {
        for (i, n) in nodes.iter().enumerate() {
            let earlier = &nodes[..i];
            if earlier.iter().any(|m| m.name == n.name) {
                return Err(GraphError::DuplicateNode(n.name.clone()));
            }
            if let Some(m) = earlier
                .iter()
                .find(|m| m.output.channel == n.output.channel)
            {
                return Err(GraphError::DuplicateOutput {
                    channel: n.output.channel.clone(),
                    first: m.name.clone(),
                    second: n.name.clone(),
                });
            }
            for p in &n.inputs {
                let (producer, found) = if p.channel == keys::CONTROL {
                    ("master".to_string(), Control::KIND)
                } else if p.channel == keys::ACTION || p.channel == keys::ACTION_LOCKSTEP {
                    ("master".to_string(), ActionMsg::KIND)
                } else {
                    match earlier.iter().find(|m| m.output.channel == p.channel) {
                        Some(m) => (m.name.clone(), m.output.kind),
                        None => {
                            return Err(GraphError::UnknownInput {
                                node: n.name.clone(),
                                channel: p.channel.clone(),
                            })
                        }
                    }
                };
                if found != p.kind {
                    return Err(GraphError::WrongKind {
                        node: n.name.clone(),
                        channel: p.channel.clone(),
                        producer,
                        wanted: p.kind.type_name(),
                        found: found.type_name(),
                    });
                }
            }
        }
        Ok(Self { nodes })
    }

    /// The graph with `node` appended (it reads what earlier nodes and the master publish).
    pub fn with(self, node: NodeSpec) -> Result<Graph, GraphError> {
        let mut nodes = self.nodes;
        nodes.push(node);
        Graph::new(nodes)
    }

    pub fn nodes(&self) -> &[NodeSpec] {
        &self.nodes
    }

    pub fn names(&self) -> Vec<&str> {
        self.nodes.iter().map(|n| n.name.as_str()).collect()
    }

    pub fn index(&self, name: &str) -> Option<usize> {
        self.nodes.iter().position(|n| n.name == name)
    }

    pub fn node(&self, name: &str) -> Result<&NodeSpec, GraphError> {
        self.index(name)
            .map(|i| &self.nodes[i])
            .ok_or_else(|| GraphError::UnknownNode(name.to_string(), self.names().join(", ")))
    }

    /// The node that publishes `channel`.
    pub fn producer(&self, channel: &str) -> Option<&NodeSpec> {
        self.nodes.iter().find(|n| n.output.channel == channel)
    }

    /// The same graph with `node`'s output moved to `channel`, and every reader of it
    /// following: how a relay stands in for a node whose data comes from outside.
    pub fn rerouted(&self, node: &str, channel: &str) -> Result<Graph, GraphError> {
        let old = self.node(node)?.output.channel.clone();
        let mut nodes = self.nodes.clone();
        for n in &mut nodes {
            if n.name == node {
                n.output.channel = channel.to_string();
            }
            for p in &mut n.inputs {
                if p.channel == old {
                    p.channel = channel.to_string();
                }
            }
        }
        Graph::new(nodes)
    }

    /// The nodes that read the master's control (the sources): what a real vehicle provides.
    pub fn sources(&self) -> Vec<&str> {
        self.nodes
            .iter()
            .filter(|n| n.reads_control)
            .map(|n| n.name.as_str())
            .collect()
    }
}

/// The tick graph of `world`: vehicle, obstacles, sonar, the tracker when the CPM asks for an
/// alpha-beta filter, CPM, reward and observation.
pub fn from_world(world: &WorldConfig) -> Graph {
    let scene = &world.scene;
    let tracker = world.cpm.tracker.alpha_beta();
    // `WorldConfig::validate` rejects a tracker with `walls` on a scene without one box of them.
    let walls = scene.walls().ok();
    let mut nodes = vec![
        crate::vehicle::node(scene),
        crate::obstacles::node(scene),
        crate::sonar::node(world.sonar),
    ];
    if let Some(p) = tracker {
        nodes.push(crate::tracker::node(p, world.sonar.noise_std, walls));
    }
    nodes.extend([
        crate::cpm::node(world.cpm_as_run(), tracker.is_some(), scene.world, walls),
        crate::reward::node(scene, world.reward.clone()),
        crate::observation::node(scene, world.obs, world.sonar.range, world.cpm.clone()),
    ]);
    Graph::new(nodes).expect("the built-in plugins form a graph")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpm::Tracker;
    use crate::plugin::Port;
    use crate::scene::Scene;
    use auv_schemas::{Pose, SonarFrame};

    fn world() -> WorldConfig {
        WorldConfig::new(Scene::load("multi-dynamic").unwrap())
    }

    #[test]
    fn the_tracker_joins_the_graph_between_sonar_and_cpm_when_asked_for() {
        let plain = from_world(&world());
        assert_eq!(
            plain.names(),
            [
                "vehicle",
                "obstacles",
                "sonar",
                "cpm",
                "reward",
                "observation"
            ]
        );
        assert_eq!(plain.sources(), ["vehicle", "obstacles", "sonar"]);
        let mut w = world();
        w.cpm.tracker = Tracker::FILTERED;
        let g = from_world(&w);
        assert_eq!(
            g.names(),
            [
                "vehicle",
                "obstacles",
                "sonar",
                "tracker",
                "cpm",
                "reward",
                "observation"
            ]
        );
        let cpm = g.node("cpm").unwrap();
        assert_eq!(cpm.inputs[1].channel, keys::TRACKS);
        assert!(!g.node("tracker").unwrap().reads_control);
        assert_eq!(g.producer(keys::TRACKS).unwrap().name, "tracker");
    }

    #[test]
    fn a_bad_graph_is_an_error_naming_the_node_and_channel() {
        let nodes = from_world(&world()).nodes().to_vec();
        let mut twice = nodes.clone();
        twice.push(nodes[0].clone());
        assert_eq!(
            Graph::new(twice).unwrap_err(),
            GraphError::DuplicateNode("vehicle".into())
        );
        // The CPM before the sonar: its frame comes from no earlier node.
        let mut order = nodes.clone();
        order.swap(2, 3);
        assert!(matches!(
            Graph::new(order).unwrap_err(),
            GraphError::UnknownInput { node, channel } if node == "cpm" && channel == keys::SONAR
        ));
        let mut wrong = nodes.clone();
        wrong[3].inputs[1] = Port::on::<Pose>(SonarFrame::CHANNEL);
        assert!(matches!(
            Graph::new(wrong).unwrap_err(),
            GraphError::WrongKind { .. }
        ));
        let g = from_world(&world());
        assert!(g
            .node("dvl")
            .unwrap_err()
            .to_string()
            .contains("vehicle, obstacles"));
    }

    #[test]
    fn rerouting_a_node_moves_its_readers_along() {
        let g = from_world(&world())
            .rerouted("sonar", "sonar/frame/lockstep")
            .unwrap();
        assert_eq!(
            g.node("sonar").unwrap().output.channel,
            "sonar/frame/lockstep"
        );
        assert_eq!(
            g.node("cpm").unwrap().inputs[1].channel,
            "sonar/frame/lockstep"
        );
        assert_eq!(
            g.node("observation").unwrap().inputs[1].channel,
            "sonar/frame/lockstep"
        );
    }
}
