//! Observation building (SPEC §6) and the safety shield's action mask.
//!
//! Layout of the `paper` observation (6 values):
//!
//! | index | value |
//! |-------|-------|
//! | 0..3  | position, `2 (p - min) / (max - min) - 1` per axis |
//! | 3     | distance to the target / world diagonal |
//! | 4     | tick / step limit |
//! | 5     | S*: worst rating of the set S, A=1, B=1/3, C=-1/3, D=-1 (1 when nothing is detected) |
//!
//! The `rich` observation appends, for [`RICH_BASE`] + 14 K values in all:
//!
//! | index  | value |
//! |--------|-------|
//! | 6..9   | unit vector to the target (0 at the target) |
//! | 9..15  | action-conditioned CPM: worst G / G_max for each action 0..5 |
//! | 15..21 | 1 if action 0..5 keeps the AUV inside the world box, else 0 |
//! | 21..   | K detection slots, nearest first, 14 values each: presence, relative centre / range (3), velocity × 5 (3), half-extents / 5 (3), rating one-hot A..D (4); zero when absent |
//!
//! This layout is part of the checkpoint format: change it only with a new observation version.

use crate::geometry::{point_box_distance_sq, v3, V3};
use crate::scene::Scene;
use auv_schemas::{
    Action, CpmRatings, ObsMode, ObservationMsg, Pose, Rating, SonarFrame, NUM_ACTIONS,
};

pub const PAPER_LEN: usize = 6;
pub const RICH_BASE: usize = 21;
pub const SLOT_LEN: usize = 14;

/// Bump when the layout above changes; stored in checkpoints.
pub const OBS_LAYOUT_VERSION: u32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObsConfig {
    pub mode: ObsMode,
    /// Number of detection slots of the rich observation.
    pub k: usize,
    /// Mask actions that leave the box or whose action-conditioned rating is D.
    pub shield: bool,
    /// Mask at `G <= shield_g * G_max` instead of at rating D (`None`: rating D, that is the
    /// CPM's lowest fraction, 0.2). Lower values let the agent pass obstacles closer. At -1
    /// it still masks moves whose whole roll-out stays within the CPM's last distance level;
    /// below -1 (with a guard that marks contact `below_floor`) it masks only the guarded
    /// moves.
    pub shield_g: Option<f64>,
    /// What the shield allows when no move clears its threshold.
    #[serde(skip_serializing_if = "ShieldFallback::is_inside")]
    pub shield_fallback: ShieldFallback,
}

/// The shield's answer when every move is below its threshold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShieldFallback {
    /// Every move that stays in the box, whatever its G.
    #[default]
    Inside,
    /// The moves that stay in the box with the highest G: the least bad.
    Best,
}

impl ShieldFallback {
    pub fn is_inside(&self) -> bool {
        *self == ShieldFallback::Inside
    }
}

impl Default for ObsConfig {
    fn default() -> Self {
        Self {
            mode: ObsMode::Paper,
            k: 7,
            shield: false,
            shield_g: None,
            shield_fallback: ShieldFallback::Inside,
        }
    }
}

impl ObsConfig {
    pub fn len(&self) -> usize {
        match self.mode {
            ObsMode::Paper => PAPER_LEN,
            ObsMode::Rich => RICH_BASE + SLOT_LEN * self.k,
        }
    }

    pub fn is_empty(&self) -> bool {
        false
    }
}

pub fn rating_value(r: Rating) -> f32 {
    match r {
        Rating::A => 1.0,
        Rating::B => 1.0 / 3.0,
        Rating::C => -1.0 / 3.0,
        Rating::D => -1.0,
    }
}

/// The observation plugin.
#[derive(Debug, Clone)]
pub struct Observer {
    config: ObsConfig,
    scene: Scene,
    sonar_range: f64,
    cpm: crate::cpm::CpmParams,
    order: Vec<(f64, usize)>,
}

impl Observer {
    pub fn new(
        scene: &Scene,
        config: ObsConfig,
        sonar_range: f64,
        cpm: crate::cpm::CpmParams,
    ) -> Self {
        Self {
            config,
            scene: scene.clone(),
            sonar_range,
            cpm,
            order: Vec::new(),
        }
    }

    pub fn config(&self) -> &ObsConfig {
        &self.config
    }

    /// The shield's verdict: bit i set when action i is allowed.
    pub fn action_mask(&self, pose: &Pose, ratings: &CpmRatings) -> u8 {
        if !self.config.shield {
            return (1 << NUM_ACTIONS) - 1;
        }
        let inside = self.inside_mask(pose);
        let g = ratings.action_g.unwrap_or([self.cpm.g_max(); NUM_ACTIONS]);
        let floor = self.config.shield_g.unwrap_or(self.cpm.fractions[2]) * self.cpm.g_max();
        let mut safe = 0u8;
        for a in 0..NUM_ACTIONS {
            if inside & (1 << a) != 0 && g[a] > floor {
                safe |= 1 << a;
            }
        }
        // Never an empty distribution: fall back to staying inside (all of it, or its best G),
        // then to anything.
        if safe != 0 {
            safe
        } else if inside != 0 {
            match self.config.shield_fallback {
                ShieldFallback::Inside => inside,
                ShieldFallback::Best => {
                    let best = (0..NUM_ACTIONS)
                        .filter(|a| inside & (1 << a) != 0)
                        .map(|a| g[a])
                        .fold(f64::NEG_INFINITY, f64::max);
                    (0..NUM_ACTIONS)
                        .filter(|&a| inside & (1 << a) != 0 && g[a] == best)
                        .fold(0u8, |m, a| m | 1 << a)
                }
            }
        } else {
            (1 << NUM_ACTIONS) - 1
        }
    }

    fn inside_mask(&self, pose: &Pose) -> u8 {
        let mut m = 0;
        for a in Action::ALL {
            let d = a.lattice_delta();
            let next = [
                pose.lattice[0] + d[0],
                pose.lattice[1] + d[1],
                pose.lattice[2] + d[2],
            ];
            if self
                .scene
                .world
                .contains(&crate::geometry::metres_from_lattice(next))
            {
                m |= 1 << a.index();
            }
        }
        m
    }

    pub fn step(
        &mut self,
        pose: &Pose,
        frame: &SonarFrame,
        ratings: &CpmRatings,
    ) -> ObservationMsg {
        let mut out = ObservationMsg::default();
        self.step_into(pose, frame, ratings, &mut out);
        out
    }

    /// [`Observer::step`] written over `out`.
    pub fn step_into(
        &mut self,
        pose: &Pose,
        frame: &SonarFrame,
        ratings: &CpmRatings,
        out: &mut ObservationMsg,
    ) {
        out.stamp = pose.stamp;
        out.mode = self.config.mode;
        out.action_mask = self.action_mask(pose, ratings);
        let values = &mut out.values;
        values.clear();
        let p = v3(pose.position);
        let w = &self.scene.world;
        let size = w.size();
        for i in 0..3 {
            values.push((2.0 * (p[i] - w.min[i]) / size[i] - 1.0) as f32);
        }
        let to_target = self.scene.target_m() - p;
        let dist = to_target.norm();
        values.push((dist / self.scene.diagonal()) as f32);
        values.push(pose.stamp.tick as f32 / self.scene.step_limit as f32);
        let worst = ratings.ratings.iter().map(|r| r.rating).max();
        values.push(worst.map(rating_value).unwrap_or(1.0));

        if self.config.mode == ObsMode::Rich {
            let dir = if dist > 0.0 {
                to_target / dist
            } else {
                V3::zeros()
            };
            values.extend([dir.x as f32, dir.y as f32, dir.z as f32]);
            let g_max = self.cpm.g_max();
            let g = ratings.action_g.unwrap_or([g_max; NUM_ACTIONS]);
            // The guard's escape search ranks trapped moves below the guard's G; the policy
            // reads them at that G, as in a world without the search.
            let lowest = self
                .cpm
                .guard
                .map_or(-g_max, |guard| guard.contact_g(g_max));
            values.extend(g.iter().map(|g| (g.max(lowest) / g_max) as f32));
            let inside = self.inside_mask(pose);
            values.extend((0..NUM_ACTIONS).map(|a| ((inside >> a) & 1) as f32));

            self.order.clear();
            for (i, d) in frame.detections.iter().enumerate() {
                self.order.push((
                    point_box_distance_sq(&p, &v3(d.center), &v3(d.half_extents)),
                    i,
                ));
            }
            self.order
                .sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            for slot in 0..self.config.k {
                match self.order.get(slot) {
                    Some(&(_, i)) => {
                        let d = &frame.detections[i];
                        let rel = (v3(d.center) - p) / self.sonar_range;
                        let (vel, rating) = ratings
                            .ratings
                            .iter()
                            .find(|r| r.track == d.track)
                            .map(|r| (v3(r.velocity), r.rating))
                            .unwrap_or((V3::zeros(), Rating::A));
                        values.push(1.0);
                        values.extend([rel.x as f32, rel.y as f32, rel.z as f32]);
                        values.extend([
                            (vel.x * 5.0) as f32,
                            (vel.y * 5.0) as f32,
                            (vel.z * 5.0) as f32,
                        ]);
                        values.extend(d.half_extents.iter().map(|h| (h / 5.0) as f32));
                        values.extend(Rating::ALL.iter().map(|r| (*r == rating) as u8 as f32));
                    }
                    None => values.extend([0.0; SLOT_LEN]),
                }
            }
        }
        debug_assert_eq!(values.len(), self.config.len());
    }
}

/// The observation node: pose, frame and ratings in, the agent's observation out.
pub fn node(
    scene: &Scene,
    config: ObsConfig,
    sonar_range: f64,
    cpm: crate::cpm::CpmParams,
) -> crate::plugin::NodeSpec {
    use crate::plugin::{NodeSpec, Port};
    let scene = scene.clone();
    NodeSpec::new(
        "observation",
        vec![
            Port::of::<Pose>(),
            Port::of::<SonarFrame>(),
            Port::of::<CpmRatings>(),
        ],
        Port::of::<ObservationMsg>(),
        move || Box::new(Observer::new(&scene, config, sonar_range, cpm.clone())),
    )
}

/// No episode state: a reset is a step.
impl crate::plugin::Plugin for Observer {
    fn step(
        &mut self,
        _stamp: auv_schemas::Stamp,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        let pose = inputs.get::<Pose>(0)?;
        let frame = inputs.get::<SonarFrame>(1)?;
        let ratings = inputs.get::<CpmRatings>(2)?;
        self.step_into(pose, frame, ratings, crate::plugin::refill(out));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpm::CpmParams;
    use auv_schemas::{Detection, Stamp, TrackRating};

    fn setup(mode: ObsMode, shield: bool) -> (Observer, Pose) {
        let scene = Scene::load("multi-dynamic").unwrap();
        let obs = Observer::new(
            &scene,
            ObsConfig {
                mode,
                k: 2,
                shield,
                shield_g: None,
                shield_fallback: ShieldFallback::Inside,
            },
            15.0,
            CpmParams::default(),
        );
        let pose = Pose {
            stamp: Stamp::new(0, 0, 693),
            lattice: [-45, 0, 30],
            position: [-9.0, 0.0, 6.0],
            last_action: Some(1),
        };
        (obs, pose)
    }

    fn frame_and_ratings(pose: &Pose) -> (SonarFrame, CpmRatings) {
        let frame = SonarFrame {
            stamp: pose.stamp,
            origin: pose.position,
            detections: vec![
                Detection {
                    track: 5,
                    center: [-9.0, 10.0, 6.0],
                    half_extents: [1.0; 3],
                },
                Detection {
                    track: 2,
                    center: [-9.0, 3.0, 6.0],
                    half_extents: [1.0; 3],
                },
            ],
        };
        let ratings = CpmRatings {
            stamp: pose.stamp,
            ratings: vec![
                TrackRating {
                    track: 5,
                    g: 30.0,
                    rating: Rating::A,
                    velocity: [0.0; 3],
                },
                TrackRating {
                    track: 2,
                    g: 10.0,
                    rating: Rating::C,
                    velocity: [0.0, -0.1, 0.0],
                },
            ],
            action_g: Some([31.4, 31.4, 1.0, 31.4, 31.4, 31.4]),
        };
        (frame, ratings)
    }

    #[test]
    fn paper_observation_is_normalised_and_reports_the_worst_rating() {
        let (mut o, pose) = setup(ObsMode::Paper, false);
        let (frame, ratings) = frame_and_ratings(&pose);
        let m = o.step(&pose, &frame, &ratings);
        assert_eq!(m.values.len(), 6);
        assert_eq!(m.values[0], -1.0);
        assert!((m.values[1] - (2.0 * 2.0 / 55.0 - 1.0) as f32).abs() < 1e-6);
        assert_eq!(m.values[2], (2.0 * 6.0 / 14.0 - 1.0) as f32);
        assert!((m.values[4] - 0.5).abs() < 1e-3);
        assert_eq!(m.values[5], -1.0 / 3.0);
        assert_eq!(m.action_mask, 0b111111);
    }

    #[test]
    fn rich_observation_orders_slots_by_distance_and_the_shield_masks() {
        let (mut o, pose) = setup(ObsMode::Rich, true);
        let (frame, ratings) = frame_and_ratings(&pose);
        let m = o.step(&pose, &frame, &ratings);
        assert_eq!(m.values.len(), RICH_BASE + 2 * SLOT_LEN);
        let slot0 = &m.values[RICH_BASE..RICH_BASE + SLOT_LEN];
        assert_eq!(slot0[0], 1.0);
        assert!(
            (slot0[2] - 0.2).abs() < 1e-6,
            "nearest (track 2, 3 m ahead) first: {slot0:?}"
        );
        assert!((slot0[5] + 0.5).abs() < 1e-6);
        assert_eq!(&slot0[10..14], &[0.0, 0.0, 1.0, 0.0]);
        // -x leaves the box (x = -9), +y is rated D.
        assert_eq!(m.action_mask, 0b111001);
        assert_eq!(m.values[15 + 1], 0.0);
    }

    #[test]
    fn shield_g_moves_the_masking_threshold() {
        let (_, pose) = setup(ObsMode::Rich, true);
        let (_, ratings) = frame_and_ratings(&pose);
        let mask_with = |shield_g, shield_fallback| {
            let scene = Scene::load("multi-dynamic").unwrap();
            let config = ObsConfig {
                mode: ObsMode::Rich,
                k: 2,
                shield: true,
                shield_g,
                shield_fallback,
            };
            Observer::new(&scene, config, 15.0, CpmParams::default()).action_mask(&pose, &ratings)
        };
        let mask_at = |shield_g| mask_with(shield_g, ShieldFallback::Inside);
        // +y has G = 1.0, about 0.03 of G_max: rated D, so masked at the default and at any
        // threshold above it, allowed below it. -x always leaves the box.
        assert_eq!(mask_at(None), 0b111001);
        assert_eq!(mask_at(Some(0.2)), 0b111001);
        assert_eq!(mask_at(Some(0.04)), 0b111001);
        assert_eq!(mask_at(Some(0.02)), 0b111101);
        assert_eq!(mask_at(Some(-0.6)), 0b111101);
        // G = 31.4 is below G_max = 31.414: a threshold of 1 masks every move, and the shield
        // falls back to the moves that stay inside.
        assert_eq!(mask_at(Some(1.0)), 0b111101);
        // With the `best` fallback, to those of them with the highest G: all but +y (and -x).
        assert_eq!(mask_with(Some(1.0), ShieldFallback::Best), 0b111001);
        // The fallback changes nothing while some move clears the threshold.
        assert_eq!(mask_with(Some(-0.6), ShieldFallback::Best), 0b111101);
        assert!(!toml::to_string(&ObsConfig::default())
            .unwrap()
            .contains("fallback"));
    }

    #[test]
    fn below_minus_one_the_shield_masks_contact_below_the_floor_and_not_a_floored_g() {
        let (_, pose) = setup(ObsMode::Rich, true);
        let (_, mut ratings) = frame_and_ratings(&pose);
        let g_max = CpmParams::default().g_max();
        // +y: contact marked below the floor; -y: G at its floor (rounded a hair under);
        // the rest clear. -x leaves the box.
        let mut g = [0.0; NUM_ACTIONS];
        g[2] = -2.0 * g_max;
        g[3] = -g_max * (1.0 + 1e-15);
        ratings.action_g = Some(g);
        let mask_at = |shield_g| {
            let scene = Scene::load("multi-dynamic").unwrap();
            let config = ObsConfig {
                mode: ObsMode::Rich,
                k: 2,
                shield: true,
                shield_g: Some(shield_g),
                shield_fallback: ShieldFallback::Inside,
            };
            Observer::new(&scene, config, 15.0, CpmParams::default()).action_mask(&pose, &ratings)
        };
        assert_eq!(mask_at(-1.0), 0b110001, "-1 masks the floored move too");
        assert_eq!(mask_at(-1.5), 0b111001, "below -1 only the contact");
    }
}
