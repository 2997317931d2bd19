//! The collision prediction model (SPEC §5, eq 8-16).
//!
//! For each detected obstacle the CPM estimates a velocity from two consecutive sonar centres,
//! rolls the AUV (repeating an action) and the obstacle (keeping its velocity) forward `m` steps,
//! scores each predicted distance, and sums the scores with discount `gamma` into `G`. `G` is
//! rated A (safe) to D (collision predicted), with thresholds kept as fractions of the maximum.

use crate::geometry::{v3, V3, LATTICE_M};
use auv_schemas::{Action, CpmRatings, Detection, Pose, Rating, SonarFrame, TrackRating, NUM_ACTIONS};
use serde::{Deserialize, Serialize};

/// How the predicted distance between AUV and obstacle is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistanceMode {
    /// AUV sphere surface to obstacle box (parry3d): meaningful for long bars and walls.
    Surface,
    /// The paper's centre-to-centre distance (eq 11), only meaningful for small cubes.
    Centre,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CpmParams {
    /// Prediction horizon in steps.
    pub m: u32,
    pub gamma: f64,
    /// Distance levels of eq 12, metres, descending: R = 2 above [0], 1 above [1], -1 above [2], else -2.
    pub levels: [f64; 3],
    /// Scores of eq 12 for the four distance bands, from far to near.
    pub scores: [f64; 4],
    /// Rating thresholds of eq 15 as fractions of the maximum G: A above [0], B above [1], C above [2].
    pub fractions: [f64; 3],
    pub distance: DistanceMode,
    pub auv_radius: f64,
}

impl Default for CpmParams {
    fn default() -> Self {
        Self {
            m: 30,
            gamma: 0.95,
            levels: [5.0, 3.5, 2.0],
            scores: [2.0, 1.0, -1.0, -2.0],
            fractions: [0.8, 0.6, 0.2],
            distance: DistanceMode::Surface,
            auv_radius: 0.5,
        }
    }
}

impl CpmParams {
    pub fn validate(&self) -> Result<(), String> {
        if self.m == 0 || self.m > 10_000 {
            return Err(format!("m = {} must be in 1..=10000", self.m));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(format!("gamma = {} must be in (0, 1]", self.gamma));
        }
        if !(self.levels[0] >= self.levels[1] && self.levels[1] >= self.levels[2]) {
            return Err(format!("levels {:?} must be descending", self.levels));
        }
        if !(self.auv_radius.is_finite() && self.auv_radius >= 0.0) {
            return Err(format!("auv_radius {} must be >= 0", self.auv_radius));
        }
        if self.scores.iter().chain(&self.levels).chain(&self.fractions).any(|x| !x.is_finite()) {
            return Err("levels, scores and fractions must be finite".into());
        }
        Ok(())
    }

    /// eq 12.
    pub fn score(&self, d: f64) -> f64 {
        if d > self.levels[0] {
            self.scores[0]
        } else if d > self.levels[1] {
            self.scores[1]
        } else if d > self.levels[2] {
            self.scores[2]
        } else {
            self.scores[3]
        }
    }

    /// The largest possible G: every step scored at the far level.
    pub fn g_max(&self) -> f64 {
        self.scores[0] * discount_sum(self.gamma, self.m)
    }

    /// eq 15.
    pub fn rating(&self, g: f64) -> Rating {
        let max = self.g_max();
        if g > self.fractions[0] * max {
            Rating::A
        } else if g > self.fractions[1] * max {
            Rating::B
        } else if g > self.fractions[2] * max {
            Rating::C
        } else {
            Rating::D
        }
    }
}

fn discount_sum(gamma: f64, m: u32) -> f64 {
    (0..m).map(|k| gamma.powi(k as i32)).sum()
}

/// Speed, yaw and pitch of a per-step displacement (eq 8-10, with the quadrant kept).
pub fn heading(v: &V3) -> (f64, f64, f64) {
    (v.norm(), v.y.atan2(v.x), v.z.atan2(v.x.hypot(v.y)))
}

/// The displacement per step of a (speed, yaw, pitch) heading (eq 13); inverse of [`heading`].
pub fn displacement(speed: f64, yaw: f64, pitch: f64) -> V3 {
    V3::new(speed * pitch.cos() * yaw.cos(), speed * pitch.cos() * yaw.sin(), speed * pitch.sin())
}

/// Per-step AUV displacement when repeating `action`; `None` holds still.
pub fn auv_step(action: Option<Action>) -> V3 {
    match action {
        Some(a) => {
            let d = a.lattice_delta();
            V3::new(d[0] as f64, d[1] as f64, d[2] as f64) * LATTICE_M
        }
        None => V3::zeros(),
    }
}

/// Precomputed roll-out constants.
#[derive(Debug, Clone)]
pub struct Predictor {
    params: CpmParams,
    discounts: Vec<f64>,
    g_max: f64,
}

impl Predictor {
    pub fn new(params: CpmParams) -> Self {
        let discounts = (0..params.m).map(|k| params.gamma.powi(k as i32)).collect();
        let g_max = params.g_max();
        Self { params, discounts, g_max }
    }

    pub fn params(&self) -> &CpmParams {
        &self.params
    }

    pub fn g_max(&self) -> f64 {
        self.g_max
    }

    /// eq 11-14: the discounted distance score of one obstacle if the AUV keeps moving by
    /// `auv_step` and the obstacle by `velocity`, both per step.
    pub fn g(&self, auv: &V3, auv_step: &V3, center: &V3, velocity: &V3, half_extents: &V3) -> f64 {
        let mut g = 0.0;
        let rel_step = auv_step - velocity;
        for (k, w) in self.discounts.iter().enumerate() {
            let rel = auv - center + rel_step * (k + 1) as f64;
            let d = match self.params.distance {
                DistanceMode::Centre => rel.norm(),
                DistanceMode::Surface => {
                    crate::geometry::sphere_box_distance(&rel, self.params.auv_radius, &V3::zeros(), half_extents)
                }
            };
            g += w * self.params.score(d);
        }
        g
    }
}

/// Obstacle memory across frames, for the velocity estimate.
#[derive(Debug, Clone, Copy)]
struct Track {
    id: u32,
    center: V3,
    tick: u32,
}

/// The CPM plugin: sonar frames in, ratings out.
#[derive(Debug, Clone)]
pub struct Cpm {
    predictor: Predictor,
    tracks: Vec<Track>,
    scratch: Vec<Track>,
}

/// One detection with its estimated velocity.
#[derive(Debug, Clone, Copy)]
pub struct Estimate {
    pub track: u32,
    pub center: V3,
    pub velocity: V3,
    pub half_extents: V3,
}

impl Cpm {
    pub fn new(params: CpmParams) -> Self {
        Self { predictor: Predictor::new(params), tracks: Vec::new(), scratch: Vec::new() }
    }

    pub fn predictor(&self) -> &Predictor {
        &self.predictor
    }

    pub fn reset(&mut self) {
        self.tracks.clear();
    }

    /// Rates the frame's detections for the action that produced `pose` (held still after a
    /// reset), and every action for the action-conditioned CPM.
    pub fn step(&mut self, pose: &Pose, frame: &SonarFrame) -> CpmRatings {
        let tick = frame.stamp.tick;
        let auv = v3(pose.position);
        let taken = auv_step(pose.last_action.and_then(Action::from_index));
        let steps: [V3; NUM_ACTIONS] = Action::ALL.map(|a| auv_step(Some(a)));
        let mut action_g = [self.predictor.g_max; NUM_ACTIONS];
        let mut ratings = Vec::with_capacity(frame.detections.len());
        self.scratch.clear();
        for d in &frame.detections {
            let e = self.estimate(d, tick);
            self.scratch.push(Track { id: d.track, center: e.center, tick });
            let g = self.predictor.g(&auv, &taken, &e.center, &e.velocity, &e.half_extents);
            ratings.push(TrackRating {
                track: d.track,
                g,
                rating: self.predictor.params.rating(g),
                velocity: [e.velocity.x, e.velocity.y, e.velocity.z],
            });
            for (slot, step) in action_g.iter_mut().zip(&steps) {
                *slot = slot.min(self.predictor.g(&auv, step, &e.center, &e.velocity, &e.half_extents));
            }
        }
        std::mem::swap(&mut self.tracks, &mut self.scratch);
        CpmRatings { stamp: frame.stamp, ratings, action_g }
    }

    fn estimate(&self, d: &Detection, tick: u32) -> Estimate {
        let center = v3(d.center);
        let velocity = match self.tracks.iter().find(|t| t.id == d.track) {
            Some(t) if tick > t.tick => (center - t.center) / (tick - t.tick) as f64,
            _ => V3::zeros(),
        };
        Estimate { track: d.track, center, velocity, half_extents: v3(d.half_extents) }
    }
}

/// One obstacle of a standalone CPM query (`auv cpm`): two consecutive centres and a size.
#[derive(Debug, Clone, Copy)]
pub struct CpmCase {
    pub prev: V3,
    pub cur: V3,
    pub half_extents: V3,
}

/// Evaluates the CPM on one situation, without state: returns (G, rating) per obstacle.
pub fn evaluate(params: &CpmParams, auv: &V3, action: Action, obstacles: &[CpmCase]) -> Vec<(f64, Rating)> {
    let p = Predictor::new(params.clone());
    let step = auv_step(Some(action));
    obstacles
        .iter()
        .map(|o| {
            let g = p.g(auv, &step, &o.cur, &(o.cur - o.prev), &o.half_extents);
            (g, params.rating(g))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_schemas::Stamp;

    #[test]
    fn g_max_and_thresholds_match_the_paper() {
        let p = CpmParams::default();
        assert!((p.g_max() - 31.414).abs() < 1e-3, "{}", p.g_max());
        assert!((0.8 * p.g_max() - 25.13).abs() < 0.01);
        assert!((0.6 * p.g_max() - 18.85).abs() < 0.01);
        assert!((0.2 * p.g_max() - 6.28).abs() < 0.01);
        assert_eq!(p.rating(31.0), Rating::A);
        assert_eq!(p.rating(20.0), Rating::B);
        assert_eq!(p.rating(10.0), Rating::C);
        assert_eq!(p.rating(6.0), Rating::D);
        assert_eq!(p.score(5.01), 2.0);
        assert_eq!(p.score(5.0), 1.0);
        assert_eq!(p.score(3.5), -1.0);
        assert_eq!(p.score(2.0), -2.0);
    }

    #[test]
    fn heading_keeps_the_quadrant_and_reproduces_the_displacement() {
        for v in [V3::new(-0.1, -0.05, 0.02), V3::new(0.0, 0.1, -0.1), V3::new(0.03, -0.2, 0.0)] {
            let (s, yaw, pitch) = heading(&v);
            assert!((displacement(s, yaw, pitch) - v).norm() < 1e-12, "{v:?}");
        }
    }

    #[test]
    fn far_obstacle_is_a_and_head_on_collision_is_d() {
        let p = CpmParams { distance: DistanceMode::Centre, ..CpmParams::default() };
        let auv = V3::new(0.0, 0.0, 6.0);
        let far = CpmCase { prev: V3::new(12.0, 0.0, 6.0), cur: V3::new(12.0, 0.0, 6.0), half_extents: V3::repeat(0.5) };
        let r = evaluate(&p, &auv, Action::MinusX, &[far]);
        assert!((r[0].0 - p.g_max()).abs() < 1e-9 && r[0].1 == Rating::A);
        // Head-on: obstacle 6 m ahead closing at 0.1 m/step while the AUV moves +y at 0.2.
        let head_on = CpmCase { prev: V3::new(0.0, 6.1, 6.0), cur: V3::new(0.0, 6.0, 6.0), half_extents: V3::repeat(0.5) };
        let (g, rating) = evaluate(&p, &auv, Action::PlusY, &[head_on])[0];
        // Centre distance after k steps: |6 - 0.3k|.
        let mut expect = 0.0;
        for k in 1..=30u32 {
            let d: f64 = (6.0 - 0.3 * k as f64).abs(); // passes through at k = 20
            let s = if d > 5.0 { 2.0 } else if d > 3.5 { 1.0 } else if d > 2.0 { -1.0 } else { -2.0 };
            expect += 0.95f64.powi(k as i32 - 1) * s;
        }
        assert!((g - expect).abs() < 1e-9, "{g} vs {expect}");
        assert_eq!(rating, Rating::D);
    }

    #[test]
    fn velocity_comes_from_consecutive_frames_and_is_zero_on_first_sight() {
        let mut cpm = Cpm::new(CpmParams::default());
        let pose = Pose { stamp: Stamp::default(), lattice: [0; 3], position: [0.0, 0.0, 6.0], last_action: Some(2) };
        let frame = |tick: u32, y: f64| SonarFrame {
            stamp: Stamp::new(0, 0, tick),
            origin: pose.position,
            detections: vec![Detection { track: 3, center: [0.0, y, 6.0], half_extents: [0.5; 3] }],
        };
        let r0 = cpm.step(&pose, &frame(0, 10.0));
        assert_eq!(r0.ratings[0].velocity, [0.0; 3]);
        let r1 = cpm.step(&pose, &frame(1, 9.9));
        assert!((r1.ratings[0].velocity[1] + 0.1).abs() < 1e-12);
        // Moving into it (+y) is worse than moving away (-y).
        assert!(r1.action_g[2] < r1.action_g[3]);
        assert!(r1.action_g.iter().all(|g| *g <= cpm.predictor().g_max()));
    }
}
