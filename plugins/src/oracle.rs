//! A ground-truth planner: time-expanded A* over the lattice, knowing every obstacle's future.
//!
//! Not a policy an AUV could run (it reads the truth), but the yardstick for feasibility
//! checks and for the shortest achievable path of a seeded episode.

use crate::geometry::{metres_from_lattice, sphere_hits_box, v3};
use crate::obstacles::Obstacles;
use crate::scene::Scene;
use auv_schemas::{Action, ObstacleTruth, Stamp};
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};

/// Why no plan came back.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    #[error("no collision-free path within the step limit")]
    Infeasible,
    #[error("search stopped after {0} expansions")]
    Budget(usize),
}

fn free(scene: &Scene, truth: &ObstacleTruth, l: [i32; 3]) -> bool {
    let p = metres_from_lattice(l);
    scene.world.contains(&p)
        && !truth
            .obstacles
            .iter()
            .any(|o| sphere_hits_box(&p, scene.auv_radius, &v3(o.center), &v3(o.half_extents)))
}

/// The shortest action sequence from start to target for episode `seed`, or why not.
pub fn shortest_path(
    scene: &Scene,
    seed: u64,
    max_expansions: usize,
) -> Result<Vec<Action>, PlanError> {
    Oracle::new(scene, seed).plan_from(scene.start, 0, max_expansions)
}

/// One episode's obstacle future, planned over from any lattice point and tick (re-planning
/// after a learner leaves the plan, for DAgger-style labels).
pub struct Oracle {
    scene: Scene,
    truths: Vec<ObstacleTruth>,
}

impl Oracle {
    pub fn new(scene: &Scene, seed: u64) -> Self {
        let mut obstacles = Obstacles::new(scene);
        let mut truths = vec![obstacles.reset(Stamp::default(), seed)];
        for t in 1..=scene.step_limit {
            truths.push(obstacles.step(Stamp::new(0, 0, t)));
        }
        Self {
            scene: scene.clone(),
            truths,
        }
    }

    /// The shortest action sequence from lattice point `from` at tick `t0` to the target.
    pub fn plan_from(
        &self,
        from: [i32; 3],
        t0: u32,
        max_expansions: usize,
    ) -> Result<Vec<Action>, PlanError> {
        let scene = &self.scene;
        let h = |l: [i32; 3]| {
            (0..3)
                .map(|i| (scene.target[i] - l[i]).unsigned_abs())
                .sum::<u32>()
        };
        type Node = ([i32; 3], u32);
        let mut parent: HashMap<Node, (Node, Action)> = HashMap::new();
        let mut open = BinaryHeap::new();
        let start: Node = (from, t0);
        open.push(Reverse((t0 + h(from), t0, from)));
        parent.insert(start, (start, Action::PlusY));
        let mut expansions = 0;
        while let Some(Reverse((_, t, l))) = open.pop() {
            if l == scene.target {
                let mut actions = Vec::with_capacity((t - t0) as usize);
                let mut node = (l, t);
                while node != start {
                    let (prev, a) = parent[&node];
                    actions.push(a);
                    node = prev;
                }
                actions.reverse();
                return Ok(actions);
            }
            expansions += 1;
            if expansions > max_expansions {
                return Err(PlanError::Budget(max_expansions));
            }
            if t >= scene.step_limit {
                continue;
            }
            for a in Action::ALL {
                let d = a.lattice_delta();
                let next = [l[0] + d[0], l[1] + d[1], l[2] + d[2]];
                let node = (next, t + 1);
                if parent.contains_key(&node) || !free(scene, &self.truths[(t + 1) as usize], next)
                {
                    continue;
                }
                parent.insert(node, ((l, t), a));
                open.push(Reverse((t + 1 + h(next), t + 1, next)));
            }
        }
        Err(PlanError::Infeasible)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bellman consistency: from any point of a shortest plan, re-planning finds the rest of
    /// it, no shorter and no longer.
    #[test]
    fn replanning_mid_path_finds_the_remaining_length() {
        let scene = Scene::load("multi-dynamic").unwrap();
        for seed in [3u64, 17] {
            let oracle = Oracle::new(&scene, seed);
            let plan = oracle.plan_from(scene.start, 0, 5_000_000).unwrap();
            assert!(plan.len() >= 250, "{}", plan.len());
            let mut l = scene.start;
            for (k, a) in plan.iter().enumerate().take(200) {
                if k % 50 == 0 {
                    let rest = oracle.plan_from(l, k as u32, 5_000_000).unwrap();
                    assert_eq!(rest.len(), plan.len() - k, "seed {seed}, step {k}");
                }
                let d = a.lattice_delta();
                l = [l[0] + d[0], l[1] + d[1], l[2] + d[2]];
            }
        }
    }
}
