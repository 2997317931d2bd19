//! Reward and termination (SPEC §7, eq 19-23).

use crate::geometry::{sphere_hits_box, v3, V3};
use crate::scene::Scene;
use auv_schemas::{CpmRatings, ObstacleTruth, Outcome, Pose, Rating, RewardMsg};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardParams {
    /// R1 when the distance to the target decreased / did not.
    pub closer: f64,
    pub not_closer: f64,
    /// R2 per rating A, B, C, D (summed over the collision prediction set).
    pub rating: [f64; 4],
    /// Include R2 (the CPM term). `lstm-ppo` turns it off.
    pub use_cpm: bool,
    /// R3 on success and on failure.
    pub success: f64,
    pub failure: f64,
    /// Success when the distance to the target is below this, metres.
    pub success_radius: f64,
    /// The paper's open readings (SPEC §7); each default is the step-reward reading.
    pub termination: Termination,
    /// With `termination = "cumulative"`: the episode ends once the return so far is at or
    /// below the first or at or above the second.
    pub return_limits: [f64; 2],
    pub r2_mode: R2Mode,
    pub time_limit: TimeLimitMode,
}

/// How "R >= 30000 or R <= -10000 ends the round" reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// R is the step reward: exactly success and failure under the default constants.
    #[default]
    Step,
    /// R is the return so far: penalties adding up to `return_limits[0]` also end it.
    Cumulative,
}

/// Which ratings R2 charges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum R2Mode {
    /// Every detected obstacle's rating (eq 21 over the collision prediction set).
    #[default]
    Sum,
    /// Only the worst rating of the step.
    Worst,
}

/// What the step limit is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeLimitMode {
    /// A truncation: the learner bootstraps the value.
    #[default]
    Truncate,
    /// A failure: R3's penalty, and a terminal state.
    Fail,
}

impl Default for RewardParams {
    fn default() -> Self {
        Self {
            closer: 3.0,
            not_closer: -4.0,
            rating: [0.2, 0.1, -10.0, -30.0],
            use_cpm: true,
            success: 30000.0,
            failure: -30000.0,
            success_radius: 0.1,
            termination: Termination::Step,
            return_limits: [-10000.0, 30000.0],
            r2_mode: R2Mode::Sum,
            time_limit: TimeLimitMode::Truncate,
        }
    }
}

impl RewardParams {
    pub fn r2(&self, ratings: &[Rating]) -> f64 {
        ratings
            .iter()
            .map(|r| match r {
                Rating::A => self.rating[0],
                Rating::B => self.rating[1],
                Rating::C => self.rating[2],
                Rating::D => self.rating[3],
            })
            .sum()
    }
}

/// The reward plugin: judges each tick against the ground truth.
#[derive(Debug, Clone)]
pub struct Reward {
    params: RewardParams,
    target: V3,
    world: crate::geometry::Aabb,
    radius: f64,
    step_limit: u32,
    prev_dist: f64,
    /// The return so far in this episode (the cumulative reading).
    return_so_far: f64,
}

impl Reward {
    pub fn new(scene: &Scene, params: RewardParams) -> Self {
        Self {
            params,
            target: scene.target_m(),
            world: scene.world,
            radius: scene.auv_radius,
            step_limit: scene.step_limit,
            prev_dist: 0.0,
            return_so_far: 0.0,
        }
    }

    pub fn params(&self) -> &RewardParams {
        &self.params
    }

    pub fn reset(&mut self, pose: &Pose) {
        self.prev_dist = (v3(pose.position) - self.target).norm();
        self.return_so_far = 0.0;
    }

    /// The outcome of the tick: collision, then leaving the box, then success, then the limit.
    pub fn outcome(&self, pose: &Pose, truth: &ObstacleTruth, dist: f64) -> Outcome {
        let p = v3(pose.position);
        if truth
            .obstacles
            .iter()
            .any(|o| sphere_hits_box(&p, self.radius, &v3(o.center), &v3(o.half_extents)))
        {
            Outcome::Collision
        } else if !self.world.contains(&p) {
            Outcome::OutOfBounds
        } else if dist < self.params.success_radius {
            Outcome::Success
        } else if pose.stamp.tick >= self.step_limit {
            Outcome::TimeLimit
        } else {
            Outcome::Running
        }
    }

    pub fn step(&mut self, pose: &Pose, truth: &ObstacleTruth, ratings: &CpmRatings) -> RewardMsg {
        let dist = (v3(pose.position) - self.target).norm();
        let p = &self.params;
        let r1 = if dist < self.prev_dist {
            p.closer
        } else {
            p.not_closer
        };
        self.prev_dist = dist;
        let r2 = match (p.use_cpm, p.r2_mode) {
            (false, _) => 0.0,
            (true, R2Mode::Sum) => ratings.ratings.iter().map(|r| p.r2(&[r.rating])).sum(),
            (true, R2Mode::Worst) => match ratings.ratings.iter().map(|r| r.rating).max() {
                Some(worst) => p.r2(&[worst]),
                None => 0.0,
            },
        };
        let mut outcome = self.outcome(pose, truth, dist);
        if outcome == Outcome::TimeLimit && p.time_limit == TimeLimitMode::Fail {
            outcome = Outcome::TimeLimitFailure;
        }
        let r3 = match outcome {
            Outcome::Success => p.success,
            Outcome::Collision | Outcome::OutOfBounds | Outcome::TimeLimitFailure => p.failure,
            Outcome::Running | Outcome::TimeLimit | Outcome::ReturnLimit | Outcome::SensorFault => {
                0.0
            }
        };
        let total = r1 + r2 + r3;
        if p.termination == Termination::Cumulative {
            self.return_so_far += total;
            let [low, high] = p.return_limits;
            if outcome == Outcome::Running
                && (self.return_so_far <= low || self.return_so_far >= high)
            {
                outcome = Outcome::ReturnLimit;
            }
        }
        RewardMsg {
            stamp: pose.stamp,
            r1,
            r2,
            r3,
            total,
            outcome,
            dist_end: dist,
        }
    }
}

/// The reward node: pose, truth and ratings in, the reward out (nothing at a reset).
pub fn node(scene: &Scene, params: RewardParams) -> crate::plugin::NodeSpec {
    use crate::plugin::{NodeSpec, Port};
    let scene = scene.clone();
    NodeSpec::new(
        "reward",
        vec![
            Port::of::<Pose>(),
            Port::of::<ObstacleTruth>(),
            Port::of::<CpmRatings>(),
        ],
        Port::of::<RewardMsg>(),
        move || Box::new(Reward::new(&scene, params.clone())),
    )
    .silent_at_reset()
}

impl crate::plugin::Plugin for Reward {
    fn reset(
        &mut self,
        _stamp: auv_schemas::Stamp,
        _seed: u64,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        Reward::reset(self, inputs.get::<Pose>(0)?);
        *out = None;
        Ok(())
    }

    fn step(
        &mut self,
        _stamp: auv_schemas::Stamp,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        let r = Reward::step(
            self,
            inputs.get::<Pose>(0)?,
            inputs.get::<ObstacleTruth>(1)?,
            inputs.get::<CpmRatings>(2)?,
        );
        crate::plugin::put(out, r);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_schemas::{ObstacleState, Stamp, TrackRating};

    fn pose(tick: u32, p: [f64; 3]) -> Pose {
        Pose {
            stamp: Stamp::new(0, 0, tick),
            lattice: [0; 3],
            position: p,
            last_action: Some(2),
        }
    }

    fn ratings(rs: &[Rating]) -> CpmRatings {
        CpmRatings {
            stamp: Stamp::default(),
            ratings: rs
                .iter()
                .map(|r| TrackRating {
                    track: 0,
                    g: 0.0,
                    rating: *r,
                    velocity: [0.0; 3],
                })
                .collect(),
            action_g: None,
        }
    }

    #[test]
    fn reward_parts_follow_eq_19_to_22() {
        let scene = Scene::load("multi-dynamic").unwrap();
        let mut r = Reward::new(&scene, RewardParams::default());
        let empty = ObstacleTruth {
            stamp: Stamp::default(),
            obstacles: vec![],
        };
        r.reset(&pose(0, [0.0, 0.0, 6.0]));
        let m = r.step(
            &pose(1, [0.0, 0.2, 6.0]),
            &empty,
            &ratings(&[Rating::A, Rating::C, Rating::D]),
        );
        assert_eq!((m.r1, m.r3, m.outcome), (3.0, 0.0, Outcome::Running));
        assert!((m.r2 - (0.2 - 10.0 - 30.0)).abs() < 1e-12);
        let m = r.step(&pose(2, [0.2, 0.2, 6.0]), &empty, &ratings(&[]));
        assert_eq!(m.r1, -4.0);
        let m = r.step(&pose(3, [0.0, 50.0, 6.0]), &empty, &ratings(&[]));
        assert_eq!((m.r3, m.outcome), (30000.0, Outcome::Success));
        let m = r.step(&pose(4, [0.0, 60.0, 6.0]), &empty, &ratings(&[]));
        assert_eq!((m.r3, m.outcome), (-30000.0, Outcome::OutOfBounds));
        let hit = ObstacleTruth {
            stamp: Stamp::default(),
            obstacles: vec![ObstacleState {
                id: 0,
                center: [0.0, 5.0, 6.0],
                half_extents: [1.0; 3],
                velocity: [0.0; 3],
            }],
        };
        let m = r.step(&pose(5, [0.0, 3.6, 6.0]), &hit, &ratings(&[]));
        assert_eq!(m.outcome, Outcome::Collision);
        let m = r.step(
            &pose(scene.step_limit, [0.0, 3.0, 6.0]),
            &empty,
            &ratings(&[]),
        );
        assert_eq!((m.outcome, m.r3), (Outcome::TimeLimit, 0.0));
        let mut no_cpm = Reward::new(
            &scene,
            RewardParams {
                use_cpm: false,
                ..RewardParams::default()
            },
        );
        no_cpm.reset(&pose(0, [0.0, 0.0, 6.0]));
        assert_eq!(
            no_cpm
                .step(&pose(1, [0.0, 0.2, 6.0]), &empty, &ratings(&[Rating::D]))
                .r2,
            0.0
        );
    }

    /// The paper's open readings, each switched on alone against the step-reward defaults.
    #[test]
    fn each_reading_of_the_end_rule_and_of_r2() {
        let scene = Scene::load("multi-dynamic").unwrap();
        let empty = ObstacleTruth {
            stamp: Stamp::default(),
            obstacles: vec![],
        };
        let with = |f: fn(&mut RewardParams)| {
            let mut p = RewardParams::default();
            f(&mut p);
            let mut r = Reward::new(&scene, p);
            r.reset(&pose(0, [0.0, 0.0, 6.0]));
            r
        };
        let d3 = ratings(&[Rating::D, Rating::C, Rating::A]);
        // R2 of the worst rating only.
        let m = with(|p| p.r2_mode = R2Mode::Worst).step(&pose(1, [0.0, 0.2, 6.0]), &empty, &d3);
        assert_eq!(m.r2, -30.0);
        // The cumulative reading: each step costs 3 - 40 + 0.2 = -36.8, so the 272nd reaches
        // -10,000 and ends the episode; the step reading goes on.
        let mut cum = with(|p| p.termination = Termination::Cumulative);
        let mut step = with(|_| {});
        let mut ended = None;
        for t in 1..400u32 {
            let y = 0.1 * t as f64;
            let m = cum.step(&pose(t, [0.0, y, 6.0]), &empty, &d3);
            assert_eq!(
                step.step(&pose(t, [0.0, y, 6.0]), &empty, &d3).outcome,
                Outcome::Running
            );
            if m.outcome != Outcome::Running {
                ended = Some((t, m.outcome, m.r3));
                break;
            }
        }
        assert_eq!(ended, Some((272, Outcome::ReturnLimit, 0.0)));
        assert!(Outcome::ReturnLimit.is_terminal());
        // The time limit as a failure: R3's penalty, terminal.
        let m = with(|p| p.time_limit = TimeLimitMode::Fail).step(
            &pose(scene.step_limit, [0.0, 3.0, 6.0]),
            &empty,
            &ratings(&[]),
        );
        assert_eq!((m.outcome, m.r3), (Outcome::TimeLimitFailure, -30000.0));
        assert!(m.outcome.is_terminal() && !m.outcome.is_truncated());
    }
}
