//! Obstacle motion (SPEC §3): `static`, `shuttle` and `bounce`, and the seeded draw of an
//! episode's initial state (random scenes, shuttle phases).

use crate::geometry::{arr, Aabb, V3};
use crate::scene::{Motion, ObstacleSpec, Scene};
use crate::seed::{self, Stream};
use auv_schemas::{ObstacleState, ObstacleTruth, Stamp};
use rand::Rng;

/// One obstacle's state within an episode.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Body {
    center: V3,
    half_extents: V3,
    velocity: V3,
    law: Law,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Law {
    Static,
    /// `s` is the arc length travelled along the round trip from `from`, in [0, 2L).
    Shuttle {
        from: V3,
        dir: V3,
        length: f64,
        speed: f64,
        s: f64,
    },
    Bounce {
        region: Aabb,
    },
}

impl Law {
    fn shuttle_point(from: &V3, dir: &V3, length: f64, s: f64) -> V3 {
        let along = if s <= length { s } else { 2.0 * length - s };
        from + dir * along
    }
}

/// The obstacle-motion plugin: owns the true obstacle states of one environment.
#[derive(Debug, Clone)]
pub struct Obstacles {
    scene: Scene,
    bodies: Vec<Body>,
}

impl Obstacles {
    pub fn new(scene: &Scene) -> Self {
        Self {
            scene: scene.clone(),
            bodies: Vec::new(),
        }
    }

    /// Draws the episode's initial obstacles from `episode_seed` and returns their truth at tick 0.
    pub fn reset(&mut self, stamp: Stamp, episode_seed: u64) -> ObstacleTruth {
        self.bodies.clear();
        let mut phase_rng = seed::rng(episode_seed, Stream::Phase);
        for spec in &self.scene.obstacles {
            self.bodies
                .push(body_from_spec(spec, self.scene.fixed_phase, &mut phase_rng));
        }
        if let Some(random) = &self.scene.random {
            let mut rng = seed::rng(episode_seed, Stream::Scene);
            let (start, target) = (self.scene.start_m(), self.scene.target_m());
            let region = random.center_region;
            for _ in 0..random.count {
                // Bounded redraws: a scene whose clearance can never be met keeps its last draw.
                let mut center = V3::zeros();
                for _ in 0..1000 {
                    center = V3::from_fn(|i, _| rng.random_range(region.min[i]..=region.max[i]));
                    if (center - start).norm() >= random.clearance
                        && (center - target).norm() >= random.clearance
                    {
                        break;
                    }
                }
                let speed = rng.random_range(random.speed[0]..=random.speed[1]);
                let velocity = random_unit(&mut rng) * speed;
                self.bodies.push(Body {
                    center,
                    half_extents: random.half_extents,
                    velocity,
                    law: Law::Bounce {
                        region: self.scene.world,
                    },
                });
            }
        }
        let mut truth = ObstacleTruth::default();
        self.write_truth(stamp, &mut truth);
        truth
    }

    /// Advances every obstacle by one step.
    pub fn step(&mut self, stamp: Stamp) -> ObstacleTruth {
        let mut truth = ObstacleTruth::default();
        self.step_into(stamp, &mut truth);
        truth
    }

    /// [`Obstacles::step`] written over `truth`.
    pub fn step_into(&mut self, stamp: Stamp, truth: &mut ObstacleTruth) {
        for b in &mut self.bodies {
            let before = b.center;
            match &mut b.law {
                Law::Static => {}
                Law::Shuttle {
                    from,
                    dir,
                    length,
                    speed,
                    s,
                } => {
                    let period = 2.0 * *length;
                    *s += *speed;
                    if *s >= period {
                        *s %= period;
                    }
                    b.center = Law::shuttle_point(from, dir, *length, *s);
                }
                Law::Bounce { region } => {
                    b.center += b.velocity;
                    region.reflect(&b.half_extents, &mut b.center, &mut b.velocity);
                    continue;
                }
            }
            b.velocity = b.center - before;
        }
        self.write_truth(stamp, truth);
    }

    fn write_truth(&self, stamp: Stamp, truth: &mut ObstacleTruth) {
        truth.stamp = stamp;
        truth.obstacles.clear();
        truth
            .obstacles
            .extend(self.bodies.iter().enumerate().map(|(i, b)| ObstacleState {
                id: i as u32,
                center: arr(&b.center),
                half_extents: arr(&b.half_extents),
                velocity: arr(&b.velocity),
            }));
    }
}

fn body_from_spec(spec: &ObstacleSpec, fixed_phase: bool, rng: &mut impl Rng) -> Body {
    match spec.motion {
        Motion::Static => Body {
            center: spec.center,
            half_extents: spec.half_extents,
            velocity: V3::zeros(),
            law: Law::Static,
        },
        Motion::Shuttle { from, to, speed } => {
            let length = (to - from).norm();
            let dir = (to - from) / length;
            // Always draw, so that the stream does not depend on `fixed_phase`.
            let drawn = rng.random_range(0.0..2.0 * length);
            let s = if fixed_phase { 0.0 } else { drawn };
            let center = Law::shuttle_point(&from, &dir, length, s);
            let velocity = if s < length {
                dir * speed
            } else {
                -dir * speed
            };
            Body {
                center,
                half_extents: spec.half_extents,
                velocity,
                law: Law::Shuttle {
                    from,
                    dir,
                    length,
                    speed,
                    s,
                },
            }
        }
        Motion::Bounce { velocity, region } => Body {
            center: spec.center,
            half_extents: spec.half_extents,
            velocity,
            law: Law::Bounce { region },
        },
    }
}

/// Uniform direction on the sphere (Marsaglia's normal trick without a normal sampler).
fn random_unit(rng: &mut impl Rng) -> V3 {
    let z: f64 = rng.random_range(-1.0..=1.0);
    let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let r = (1.0 - z * z).max(0.0).sqrt();
    V3::new(r * phi.cos(), r * phi.sin(), z)
}

/// The obstacle-motion node: seeded by the master's control, the true obstacles out.
pub fn node(scene: &Scene) -> crate::plugin::NodeSpec {
    use crate::plugin::{NodeSpec, Port};
    let scene = scene.clone();
    NodeSpec::new(
        "obstacles",
        vec![],
        Port::of::<ObstacleTruth>(),
        move || Box::new(Obstacles::new(&scene)),
    )
    .seeded()
}

impl crate::plugin::Plugin for Obstacles {
    fn reset(
        &mut self,
        stamp: Stamp,
        seed: u64,
        _inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        use auv_schemas::Message;
        *out = Some(Obstacles::reset(self, stamp, seed).into_any());
        Ok(())
    }

    fn step(
        &mut self,
        stamp: Stamp,
        _inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        self.step_into(stamp, crate::plugin::refill(out));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::v3;

    fn scene(text: &str) -> Scene {
        Scene::parse(text, "t.toml").unwrap()
    }

    const SHUTTLE: &str = r#"
name = "s"
[world]
min = [-5, -5, -5]
max = [5, 5, 5]
start = [0, 0, 0]
target = [0, 4, 0]
fixed_phase = true
[[obstacle]]
center = [0, 0, 0]
half_extents = [0.5, 0.5, 0.5]
motion = { kind = "shuttle", to = [1, 0, 0], speed = 0.25 }
"#;

    #[test]
    fn shuttle_reverses_at_each_end() {
        let mut o = Obstacles::new(&scene(SHUTTLE));
        let t0 = o.reset(Stamp::default(), 1);
        assert_eq!(t0.obstacles[0].center, [0.0, 0.0, 0.0]);
        let xs: Vec<f64> = (1..=9)
            .map(|k| o.step(Stamp::new(0, 0, k)).obstacles[0].center[0])
            .collect();
        let expect = [0.25, 0.5, 0.75, 1.0, 0.75, 0.5, 0.25, 0.0, 0.25];
        for (x, e) in xs.iter().zip(expect) {
            assert!((x - e).abs() < 1e-12, "{xs:?}");
        }
        let v = o.step(Stamp::default()).obstacles[0].velocity;
        assert!((v[0] - 0.25).abs() < 1e-12);
    }

    #[test]
    fn seeded_phases_differ_between_seeds_and_repeat_within_one() {
        let s = scene(&SHUTTLE.replace("fixed_phase = true", "fixed_phase = false"));
        let mut o = Obstacles::new(&s);
        let a = o.reset(Stamp::default(), 1);
        let b = o.reset(Stamp::default(), 2);
        let a2 = o.reset(Stamp::default(), 1);
        assert_eq!(a, a2);
        assert_ne!(a, b);
    }

    #[test]
    fn bounce_reflects_off_the_region() {
        let s = scene(
            r#"
name = "b"
[world]
min = [0, 0, 0]
max = [4, 4, 4]
start = [0.2, 0.2, 0.2]
target = [3, 3, 3]
step_limit = 100
[[obstacle]]
center = [3.0, 2, 2]
half_extents = [0.5, 0.5, 0.5]
motion = { kind = "bounce", velocity = [0.3, 0, 0] }
"#,
        );
        let mut o = Obstacles::new(&s);
        o.reset(Stamp::default(), 0);
        let t1 = o.step(Stamp::default());
        assert!((t1.obstacles[0].center[0] - 3.3).abs() < 1e-12);
        let t2 = o.step(Stamp::default()); // 3.6 > 3.5 -> reflected to 3.4
        assert!((t2.obstacles[0].center[0] - 3.4).abs() < 1e-12);
        assert!(t2.obstacles[0].velocity[0] < 0.0);
    }

    #[test]
    fn random_scene_is_a_pure_function_of_the_seed() {
        let s = Scene::load("random").unwrap();
        let mut o = Obstacles::new(&s);
        let a = o.reset(Stamp::default(), 7);
        let b = o.reset(Stamp::default(), 8);
        assert_eq!(a, Obstacles::new(&s).reset(Stamp::default(), 7));
        assert_ne!(a, b);
        assert_eq!(a.obstacles.len(), 7);
        for ob in &a.obstacles {
            let c = v3(ob.center);
            assert!((c - s.start_m()).norm() >= 5.0 && (c - s.target_m()).norm() >= 5.0);
            let speed = v3(ob.velocity).norm();
            assert!((0.02..=0.15 + 1e-12).contains(&speed), "{speed}");
        }
    }
}
