//! Scripted policies: the baselines and yardsticks a learned agent is compared with.

use crate::cpm::CpmParams;
use crate::geometry::metres_from_lattice;
use crate::scene::Scene;
use crate::seed::{self, Stream};
use auv_schemas::{Action, Pose, Rating, NUM_ACTIONS};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScriptedKind {
    /// Step along the axis that most reduces the distance to the target.
    Greedy,
    /// Among closer moves that the action-conditioned CPM deems safe, the best-rated; else the
    /// best-rated move that stays in the box.
    CpmGreedy,
    /// Uniform over the six moves (seeded).
    Random,
}

impl std::str::FromStr for ScriptedKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "greedy" => Ok(Self::Greedy),
            "cpm-greedy" => Ok(Self::CpmGreedy),
            "random" => Ok(Self::Random),
            other => Err(format!(
                "unknown scripted policy `{other}` (greedy, cpm-greedy, random)"
            )),
        }
    }
}

impl ScriptedKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Greedy => "greedy",
            Self::CpmGreedy => "cpm-greedy",
            Self::Random => "random",
        }
    }
}

/// Moves from `lattice` sorted by the distance to `target` they remove (largest first, ties to
/// the axis with the most distance left, then to the lower action index), with that reduction.
/// The order every greedy planner here picks from.
pub fn greedy_order(target: [i32; 3], lattice: [i32; 3]) -> [(i32, Action); 6] {
    let mut out = Action::ALL.map(|a| {
        let d = a.lattice_delta();
        let gain: i32 = (0..3)
            .map(|i| (target[i] - lattice[i]).abs() - (target[i] - lattice[i] - d[i]).abs())
            .sum();
        let remaining = (0..3)
            .filter(|&i| d[i] != 0)
            .map(|i| (target[i] - lattice[i]).abs())
            .sum::<i32>();
        (gain * 1_000_000 + remaining, a)
    });
    out.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.index().cmp(&b.1.index())));
    out.map(|(score, a)| (score.div_euclid(1_000_000), a))
}

#[derive(Debug, Clone)]
pub struct Scripted {
    kind: ScriptedKind,
    scene: Scene,
    cpm: CpmParams,
    rng: ChaCha8Rng,
}

impl Scripted {
    pub fn new(kind: ScriptedKind, scene: &Scene, cpm: CpmParams) -> Self {
        Self {
            kind,
            scene: scene.clone(),
            cpm,
            rng: seed::rng(0, Stream::Policy),
        }
    }

    pub fn kind(&self) -> ScriptedKind {
        self.kind
    }

    pub fn reset(&mut self, episode_seed: u64) {
        self.rng = seed::rng(episode_seed, Stream::Policy);
    }

    /// The next action from the vehicle's pose and the CPM's action-conditioned scores.
    /// Whether the planner reads the action-conditioned CPM (the environment must compute it).
    pub fn needs_action_conditioned_cpm(&self) -> bool {
        self.kind == ScriptedKind::CpmGreedy
    }

    /// The next action. `action_g` is the action-conditioned CPM; without it `cpm-greedy`
    /// sees every move as safe and behaves as `greedy`.
    pub fn act(&mut self, pose: &Pose, action_g: Option<&[f64; NUM_ACTIONS]>) -> Action {
        match self.kind {
            ScriptedKind::Random => Action::ALL[self.rng.random_range(0..6)],
            ScriptedKind::Greedy => self.greedy_order(pose)[0].1,
            ScriptedKind::CpmGreedy => {
                let far = [self.cpm.g_max(); NUM_ACTIONS];
                self.cpm_greedy(pose, action_g.unwrap_or(&far))
            }
        }
    }

    fn greedy_order(&self, pose: &Pose) -> [(i32, Action); 6] {
        greedy_order(self.scene.target, pose.lattice)
    }

    fn inside(&self, pose: &Pose, a: Action) -> bool {
        let d = a.lattice_delta();
        let next = [
            pose.lattice[0] + d[0],
            pose.lattice[1] + d[1],
            pose.lattice[2] + d[2],
        ];
        self.scene.world.contains(&metres_from_lattice(next))
    }

    fn cpm_greedy(&self, pose: &Pose, action_g: &[f64; NUM_ACTIONS]) -> Action {
        let order = self.greedy_order(pose);
        let g = |a: Action| action_g[a.index() as usize];
        let safe = |a: Action| matches!(self.cpm.rating(g(a)), Rating::A | Rating::B | Rating::C);
        // Closer moves first: the best-rated safe one, ties going to the larger gain.
        let mut best: Option<Action> = None;
        for &(gain, a) in &order {
            if gain > 0 && safe(a) && self.inside(pose, a) && best.is_none_or(|b| g(a) > g(b)) {
                best = Some(a);
            }
        }
        if let Some(a) = best {
            return a;
        }
        // Otherwise the best-rated move that stays in the box, ties going to the larger gain.
        for &(_, a) in &order {
            if self.inside(pose, a) && best.is_none_or(|b| g(a) > g(b)) {
                best = Some(a);
            }
        }
        best.unwrap_or(order[0].1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_schemas::Stamp;

    fn pose(l: [i32; 3]) -> Pose {
        Pose {
            stamp: Stamp::default(),
            lattice: l,
            position: crate::geometry::arr(&metres_from_lattice(l)),
            last_action: None,
        }
    }

    fn ratings(action_g: [f64; 6]) -> Option<&'static [f64; 6]> {
        Some(Box::leak(Box::new(action_g)))
    }

    #[test]
    fn greedy_heads_for_the_target_and_cpm_greedy_dodges() {
        let scene = Scene::load("multi-dynamic").unwrap();
        let mut g = Scripted::new(ScriptedKind::Greedy, &scene, CpmParams::default());
        assert_eq!(g.act(&pose(scene.start), ratings([31.4; 6])), Action::PlusY);
        assert_eq!(
            g.act(&pose([5, 250, 30]), ratings([31.4; 6])),
            Action::MinusX
        );
        let mut c = Scripted::new(ScriptedKind::CpmGreedy, &scene, CpmParams::default());
        assert_eq!(c.act(&pose(scene.start), ratings([31.4; 6])), Action::PlusY);
        // +y predicted dangerous: no closer move is safe, take the best-rated one.
        assert_eq!(
            c.act(
                &pose(scene.start),
                ratings([20.0, 30.0, 2.0, 25.0, 28.0, 10.0])
            ),
            Action::MinusX
        );
        // Off to the side, +x is closer too and safe.
        assert_eq!(
            c.act(
                &pose([-5, 0, 30]),
                ratings([30.0, 31.4, 2.0, 31.4, 31.4, 31.4])
            ),
            Action::PlusX
        );
    }
}
