//! Sonar emulation (SPEC §4). With the default settings it is exact: every obstacle within range
//! is reported with its true centre and size. Noise, detection probability, field of view and
//! occlusion are opt-in and all draw from the episode's sonar stream. For training a policy that
//! does not rely on one sonar, `randomise` draws the noise and the detection probability of each
//! episode from ranges, from a stream of their own.

use crate::geometry::{arr, point_box_distance_sq, segment_hits_box, v3, V3};
use crate::seed::{self, Stream};
use auv_schemas::{Detection, ObstacleTruth, Pose, SonarFrame};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SonarConfig {
    /// Maximum range to the obstacle surface, metres.
    pub range: f64,
    /// Half-angle of the view cone around +y, degrees; `None` sees all directions.
    pub fov_half_angle_deg: Option<f64>,
    /// Standard deviation of Gaussian noise on each centre coordinate, metres.
    pub noise_std: f64,
    /// Probability that an obstacle in view is reported.
    pub detection_probability: f64,
    /// Hide obstacles whose centre is behind another obstacle.
    pub occlusion: bool,
    /// With `occlusion`, whether a box that overlaps the obstacle can hide it. The ray to the
    /// centre of either of two overlapping boxes crosses the other, so with `true` (the
    /// realistic sonar's, and that of every published figure) two overlapping obstacles hide
    /// each other however near they are; a sonar would see the nearer faces. `false` hides an
    /// obstacle only behind boxes apart from it.
    #[serde(skip_serializing_if = "is_true")]
    pub overlaps_occlude: bool,
    /// Per-episode draws of the parameters above; none: every episode has these.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub randomise: Option<SonarRanges>,
}

/// A sonar parameter that episodes may draw and that robustness curves vary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SonarParam {
    NoiseStd,
    DetectionProbability,
}

impl SonarParam {
    pub fn of(self, c: &SonarConfig) -> f64 {
        match self {
            Self::NoiseStd => c.noise_std,
            Self::DetectionProbability => c.detection_probability,
        }
    }

    /// `c` with this parameter set to `v` in every episode.
    pub fn with(self, c: &SonarConfig, v: f64) -> SonarConfig {
        let mut c = *c;
        match self {
            Self::NoiseStd => c.noise_std = v,
            Self::DetectionProbability => c.detection_probability = v,
        }
        c.fix(self);
        c
    }

    /// The axis label of a figure.
    pub fn axis(self) -> &'static str {
        match self {
            Self::NoiseStd => "sonar position noise σ (m)",
            Self::DetectionProbability => "sonar detection probability",
        }
    }
}

/// Ranges `[low, high]` from which each episode draws a sonar parameter, uniformly, from its
/// seed; a parameter without a range keeps the configured value.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SonarRanges {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise_std: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detection_probability: Option<[f64; 2]>,
}

impl Default for SonarConfig {
    fn default() -> Self {
        Self {
            range: 15.0,
            fov_half_angle_deg: None,
            noise_std: 0.0,
            detection_probability: 1.0,
            occlusion: false,
            overlaps_occlude: true,
            randomise: None,
        }
    }
}

fn is_true(b: &bool) -> bool {
    *b
}

impl SonarConfig {
    /// The realistic sonar of the harder evaluation tier.
    pub fn realistic() -> Self {
        Self {
            noise_std: 0.1,
            detection_probability: 0.95,
            occlusion: true,
            ..Self::default()
        }
    }

    /// Stops randomising `param`: every episode has its configured value.
    pub fn fix(&mut self, param: SonarParam) {
        if let Some(r) = &mut self.randomise {
            match param {
                SonarParam::NoiseStd => r.noise_std = None,
                SonarParam::DetectionProbability => r.detection_probability = None,
            }
            if r.noise_std.is_none() && r.detection_probability.is_none() {
                self.randomise = None;
            }
        }
    }

    /// The sonar of the episode of `episode_seed`: this one, with the randomised parameters
    /// drawn. Both draws are made whichever ranges are given, so one range does not move the
    /// other's values.
    pub fn of_episode(&self, episode_seed: u64) -> SonarConfig {
        let Some(r) = self.randomise else {
            return *self;
        };
        let mut rng = seed::rng(episode_seed, Stream::SonarParams);
        self.drawn_at(&r, (rng.random(), rng.random()))
    }

    /// This sonar with each randomised parameter at fraction `u` (noise, detection) of its
    /// range, and no range left.
    fn drawn_at(&self, r: &SonarRanges, (u_noise, u_pd): (f64, f64)) -> SonarConfig {
        let within = |range: Option<[f64; 2]>, fixed: f64, u: f64| {
            range.map_or(fixed, |[lo, hi]| lo + (hi - lo) * u)
        };
        SonarConfig {
            noise_std: within(r.noise_std, self.noise_std, u_noise),
            detection_probability: within(
                r.detection_probability,
                self.detection_probability,
                u_pd,
            ),
            randomise: None,
            ..*self
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if let Some(r) = &self.randomise {
            for (name, range) in [
                ("noise_std", r.noise_std),
                ("detection_probability", r.detection_probability),
            ] {
                if let Some([lo, hi]) = range {
                    if lo.is_nan() || hi.is_nan() || lo > hi {
                        return Err(format!(
                            "sonar randomise.{name} [{lo}, {hi}]: low must be <= high"
                        ));
                    }
                }
            }
            // Both ends must be sonars of their own.
            for u in [0.0, 1.0] {
                let end = self.drawn_at(r, (u, u));
                end.validate()
                    .map_err(|e| format!("sonar randomise: {e}"))?;
            }
        }
        if !(self.range.is_finite() && self.range > 0.0) {
            return Err(format!("sonar range {} must be > 0", self.range));
        }
        if !(self.noise_std.is_finite() && self.noise_std >= 0.0) {
            return Err(format!("sonar noise {} must be >= 0", self.noise_std));
        }
        if !(0.0..=1.0).contains(&self.detection_probability) {
            return Err(format!(
                "detection probability {} must be in [0, 1]",
                self.detection_probability
            ));
        }
        if let Some(a) = self.fov_half_angle_deg {
            if !(a > 0.0 && a <= 180.0) {
                return Err(format!("field-of-view half angle {a} must be in (0, 180]"));
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub struct Sonar {
    config: SonarConfig,
    /// This episode's sonar: `config` with its randomised parameters drawn.
    episode: SonarConfig,
    rng: ChaCha8Rng,
}

impl Sonar {
    pub fn new(config: SonarConfig) -> Self {
        Self {
            config,
            episode: config.of_episode(0),
            rng: seed::rng(0, Stream::Sonar),
        }
    }

    pub fn config(&self) -> &SonarConfig {
        &self.config
    }

    /// The sonar of the current episode ([`SonarConfig::of_episode`]).
    pub fn episode_config(&self) -> &SonarConfig {
        &self.episode
    }

    pub fn reset(&mut self, episode_seed: u64) {
        self.rng = seed::rng(episode_seed, Stream::Sonar);
        self.episode = self.config.of_episode(episode_seed);
    }

    pub fn step(&mut self, pose: &Pose, truth: &ObstacleTruth) -> SonarFrame {
        let mut frame = SonarFrame::default();
        self.step_into(pose, truth, &mut frame);
        frame
    }

    /// [`Sonar::step`] written over `frame`.
    pub fn step_into(&mut self, pose: &Pose, truth: &ObstacleTruth, frame: &mut SonarFrame) {
        frame.stamp = pose.stamp;
        frame.origin = pose.position;
        let detections = &mut frame.detections;
        detections.clear();
        let origin = v3(pose.position);
        let c = &self.episode;
        let noise = Normal::new(0.0, c.noise_std.max(0.0)).expect("std validated >= 0");
        let cos_fov = c.fov_half_angle_deg.map(|a| a.to_radians().cos());
        let range2 = c.range * c.range;
        for o in &truth.obstacles {
            let center = v3(o.center);
            let half = v3(o.half_extents);
            // Draw for every obstacle, in or out of view, so that one obstacle's visibility does
            // not shift the others' draws. An exact sonar draws nothing.
            let p_draw: f64 = if c.detection_probability < 1.0 {
                self.rng.random()
            } else {
                0.0
            };
            let n = if c.noise_std > 0.0 {
                V3::new(
                    noise.sample(&mut self.rng),
                    noise.sample(&mut self.rng),
                    noise.sample(&mut self.rng),
                )
            } else {
                V3::zeros()
            };
            if point_box_distance_sq(&origin, &center, &half) > range2 {
                continue;
            }
            if let Some(cos_fov) = cos_fov {
                let to = center - origin;
                let n2 = to.norm();
                if n2 > 0.0 && to.y / n2 < cos_fov {
                    continue;
                }
            }
            if c.occlusion
                && truth.obstacles.iter().any(|other| {
                    other.id != o.id
                        && (c.overlaps_occlude || !boxes_overlap(o, other))
                        && segment_hits_box(
                            &origin,
                            &center,
                            &v3(other.center),
                            &v3(other.half_extents),
                        )
                })
            {
                continue;
            }
            if p_draw >= c.detection_probability {
                continue;
            }
            let measured = center + n;
            detections.push(Detection {
                track: o.id,
                center: arr(&measured),
                half_extents: o.half_extents,
            });
        }
    }
}

/// Whether two obstacles' boxes share interior.
fn boxes_overlap(a: &auv_schemas::ObstacleState, b: &auv_schemas::ObstacleState) -> bool {
    (0..3).all(|i| (a.center[i] - b.center[i]).abs() < a.half_extents[i] + b.half_extents[i])
}

/// The sonar node: pose and truth in, the frame out; seeded for its noise.
pub fn node(config: SonarConfig) -> crate::plugin::NodeSpec {
    use crate::plugin::{NodeSpec, Port};
    NodeSpec::new(
        "sonar",
        vec![Port::of::<Pose>(), Port::of::<ObstacleTruth>()],
        Port::of::<SonarFrame>(),
        move || Box::new(Sonar::new(config)),
    )
    .seeded()
}

impl crate::plugin::Plugin for Sonar {
    fn reset(
        &mut self,
        stamp: auv_schemas::Stamp,
        seed: u64,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        Sonar::reset(self, seed);
        crate::plugin::Plugin::step(self, stamp, inputs, out)
    }

    fn step(
        &mut self,
        _stamp: auv_schemas::Stamp,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        let (pose, truth) = (inputs.get::<Pose>(0)?, inputs.get::<ObstacleTruth>(1)?);
        self.step_into(pose, truth, crate::plugin::refill(out));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_schemas::{ObstacleState, Stamp};

    fn pose() -> Pose {
        Pose {
            stamp: Stamp::default(),
            lattice: [0, 0, 0],
            position: [0.0, 0.0, 0.0],
            last_action: None,
        }
    }

    fn cube(id: u32, c: [f64; 3]) -> ObstacleState {
        ObstacleState {
            id,
            center: c,
            half_extents: [0.5; 3],
            velocity: [0.0; 3],
        }
    }

    fn randomised() -> SonarConfig {
        SonarConfig {
            randomise: Some(SonarRanges {
                noise_std: Some([0.0, 0.3]),
                detection_probability: Some([0.8, 1.0]),
            }),
            ..SonarConfig::realistic()
        }
    }

    #[test]
    fn randomised_parameters_are_drawn_per_episode_within_their_ranges() {
        let r = randomised();
        let draws: Vec<SonarConfig> = (0..200).map(|s| r.of_episode(s)).collect();
        for (s, d) in draws.iter().enumerate() {
            assert_eq!(*d, r.of_episode(s as u64), "same seed, same sonar");
            assert!((0.0..=0.3).contains(&d.noise_std), "{d:?}");
            assert!((0.8..=1.0).contains(&d.detection_probability), "{d:?}");
            assert_eq!((d.occlusion, d.range, d.randomise), (true, 15.0, None));
        }
        // Spread over the ranges, not one value.
        let (lo, hi) = draws.iter().fold((1.0f64, 0.0f64), |(lo, hi), d| {
            (lo.min(d.noise_std), hi.max(d.noise_std))
        });
        assert!(lo < 0.03 && hi > 0.27, "noise drawn in [{lo}, {hi}]");
        // A range given alone draws the same value as beside the other.
        let noise_only = SonarConfig {
            randomise: Some(SonarRanges {
                noise_std: Some([0.0, 0.3]),
                detection_probability: None,
            }),
            ..SonarConfig::realistic()
        };
        let d = noise_only.of_episode(7);
        assert_eq!(d.noise_std, r.of_episode(7).noise_std);
        assert_eq!(d.detection_probability, 0.95);
        // Without ranges every episode has the configured sonar.
        assert_eq!(
            SonarConfig::realistic().of_episode(7),
            SonarConfig::realistic()
        );
    }

    #[test]
    fn a_randomised_sonar_sees_what_the_fixed_sonar_of_its_draw_sees() {
        let truth = ObstacleTruth {
            stamp: Stamp::default(),
            obstacles: (0..12)
                .map(|i| cube(i, [i as f64 - 6.0, 4.0 + i as f64, 1.0]))
                .collect(),
        };
        let r = randomised();
        for seed in [3, 4, 5] {
            let mut a = Sonar::new(r);
            let mut b = Sonar::new(r.of_episode(seed));
            a.reset(seed);
            b.reset(seed);
            assert_eq!(*a.episode_config(), r.of_episode(seed));
            for _ in 0..5 {
                assert_eq!(a.step(&pose(), &truth), b.step(&pose(), &truth));
            }
        }
    }

    #[test]
    fn sonar_ranges_are_checked_and_absent_ones_not_written() {
        let text = serde_json::to_string(&SonarConfig::realistic()).unwrap();
        assert!(!text.contains("randomise"), "{text}");
        let back: SonarConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back, SonarConfig::realistic());
        assert_eq!(randomised().validate(), Ok(()));
        let bad = |r: SonarRanges| {
            SonarConfig {
                randomise: Some(r),
                ..SonarConfig::default()
            }
            .validate()
            .unwrap_err()
        };
        let e = bad(SonarRanges {
            noise_std: Some([0.3, 0.1]),
            ..SonarRanges::default()
        });
        assert!(e.contains("low must be <= high"), "{e}");
        let e = bad(SonarRanges {
            detection_probability: Some([0.9, 1.2]),
            ..SonarRanges::default()
        });
        assert!(e.contains("detection probability 1.2"), "{e}");
        let e = bad(SonarRanges {
            noise_std: Some([-0.1, 0.1]),
            ..SonarRanges::default()
        });
        assert!(e.contains("noise -0.1"), "{e}");
    }

    #[test]
    fn exact_by_default_and_limited_by_range_to_the_surface() {
        let truth = ObstacleTruth {
            stamp: Stamp::default(),
            obstacles: vec![
                cube(0, [0.0, 15.4, 0.0]),
                cube(1, [0.0, 15.6, 0.0]),
                cube(2, [3.0, 0.0, 0.0]),
            ],
        };
        let f = Sonar::new(SonarConfig::default()).step(&pose(), &truth);
        let ids: Vec<u32> = f.detections.iter().map(|d| d.track).collect();
        assert_eq!(ids, vec![0, 2]);
        assert_eq!(f.detections[0].center, [0.0, 15.4, 0.0]);
    }

    #[test]
    fn field_of_view_and_occlusion_hide_obstacles() {
        let truth = ObstacleTruth {
            stamp: Stamp::default(),
            obstacles: vec![
                cube(0, [0.0, 5.0, 0.0]),
                cube(1, [0.0, 10.0, 0.0]),
                cube(2, [0.0, -5.0, 0.0]),
            ],
        };
        let cfg = SonarConfig {
            fov_half_angle_deg: Some(60.0),
            occlusion: true,
            ..SonarConfig::default()
        };
        let f = Sonar::new(cfg).step(&pose(), &truth);
        let ids: Vec<u32> = f.detections.iter().map(|d| d.track).collect();
        assert_eq!(ids, vec![0], "1 is occluded by 0, 2 is behind the AUV");
    }

    #[test]
    fn overlapping_obstacles_hide_each_other_unless_overlaps_are_told_apart() {
        // Two cubes (half-extent 0.5 m) overlapping 1.5 m ahead, a third behind the pair:
        // each ray to a centre of the pair crosses the other box.
        let truth = ObstacleTruth {
            stamp: Stamp::default(),
            obstacles: vec![
                cube(0, [0.0, 1.5, 0.0]),
                cube(1, [0.3, 1.8, 0.3]),
                cube(2, [0.0, 6.0, 0.0]),
            ],
        };
        let seen = |overlaps_occlude| {
            let cfg = SonarConfig {
                occlusion: true,
                overlaps_occlude,
                ..SonarConfig::default()
            };
            let f = Sonar::new(cfg).step(&pose(), &truth);
            f.detections.iter().map(|d| d.track).collect::<Vec<u32>>()
        };
        assert_eq!(seen(true), Vec::<u32>::new(), "the pair hides itself and 2");
        assert_eq!(seen(false), vec![0, 1], "2 stays behind the pair");
        // Written only when it is not the default, so that every sonar written before reads
        // the same.
        let text = serde_json::to_string(&SonarConfig::realistic()).unwrap();
        assert!(!text.contains("overlaps_occlude"), "{text}");
        let apart: SonarConfig =
            serde_json::from_str(r#"{"occlusion": true, "overlaps_occlude": false}"#).unwrap();
        assert!(apart.occlusion && !apart.overlaps_occlude);
    }

    #[test]
    fn noise_and_dropouts_are_seeded() {
        let truth = ObstacleTruth {
            stamp: Stamp::default(),
            obstacles: (0..20)
                .map(|i| cube(i, [i as f64 * 0.5 - 5.0, 4.0, 0.0]))
                .collect(),
        };
        let cfg = SonarConfig {
            noise_std: 0.1,
            detection_probability: 0.5,
            ..SonarConfig::default()
        };
        let mut a = Sonar::new(cfg);
        let mut b = Sonar::new(cfg);
        a.reset(5);
        b.reset(5);
        let fa = a.step(&pose(), &truth);
        assert_eq!(fa, b.step(&pose(), &truth));
        assert!(fa.detections.len() < 20 && !fa.detections.is_empty());
        assert!(fa.detections.iter().any(|d| d.center[1] != 4.0));
    }
}
