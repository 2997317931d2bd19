//! The tracker plugin: sonar frames in, filtered tracks out (`tracker/tracks`).
//!
//! Per track id, an alpha-beta filter: `x += v dt + alpha r`, `v += beta r / dt`, with `r` the
//! residual of the new centre against the prediction. A residual beyond `gate` metres (a
//! bounce, or a track re-acquired far off) restarts the track from its last two centres. A
//! track unseen for up to `coast` frames keeps its state and is published as coasting.
//!
//! With `walls` and the scene's box of walls ([`crate::scene::Scene::walls`]), the prediction
//! of a track whose box would pass a wall comes back off it with the velocity's normal
//! component reversed: the law of the scenes' `bounce` obstacles (SPEC §3). Without it a
//! track lags each bounce by the filter's settling time, or restarts when the residual passes
//! the gate.
//!
//! Each track carries a variance per coordinate. For a filter in steady state with white
//! measurement noise σ² (the sonar's `noise_std`), the noise-only variance reduction ratios of
//! the alpha-beta filter give `position_var = σ² (2α² + 2β − 3αβ) / (α (4 − 2α − β))` and
//! `velocity_var = σ² 2β² / (α (4 − 2α − β)) / dt²`. A track seen once has `position_var = σ²`
//! and the prior [`VELOCITY_PRIOR_VAR`]; a restarted one the variance of a two-point
//! difference, `2σ² / dt²`. Coasting adds `k² velocity_var` to the position after k frames.

use crate::geometry::{v3, Aabb, V3};
use auv_schemas::{SonarFrame, TrackEstimate, Tracks};

/// Velocity variance of a track seen once, (m/step)²: its velocity is unknown, and 1 m/step
/// is several times any obstacle speed of the scenes.
pub const VELOCITY_PRIOR_VAR: f64 = 1.0;

/// The filter's gains and limits (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlphaBetaParams {
    pub alpha: f64,
    pub beta: f64,
    pub gate: f64,
    pub coast: u32,
    /// Reflect predictions off the walls the obstacles bounce off (with [`AlphaBetaTracker::within`]).
    pub walls: bool,
}

#[derive(Debug, Clone, Copy)]
struct Track {
    id: u32,
    center: V3,
    /// `None` until the track has two centres.
    velocity: Option<V3>,
    half_extents: V3,
    tick: u32,
    position_var: f64,
    velocity_var: f64,
}

/// Alpha-beta tracks of one environment.
#[derive(Debug, Clone)]
pub struct AlphaBetaTracker {
    params: AlphaBetaParams,
    /// Measurement noise variance per coordinate, m².
    noise_var: f64,
    /// The filter's steady-state variances (position, velocity at dt = 1).
    steady: (f64, f64),
    tracks: Vec<Track>,
    scratch: Vec<Track>,
    /// The box predictions reflect off, with `walls`.
    bounds: Option<Aabb>,
}

impl AlphaBetaTracker {
    pub fn new(params: AlphaBetaParams, noise_std: f64) -> Self {
        let noise_var = noise_std * noise_std;
        Self {
            params,
            noise_var,
            steady: steady(params, noise_var),
            tracks: Vec::new(),
            scratch: Vec::new(),
            bounds: None,
        }
    }

    /// The tracker of a scene whose obstacles stay inside `walls` and bounce off its faces
    /// ([`crate::scene::Scene::walls`]): with the `walls` parameter, predictions reflect off
    /// them. Without a box, predictions go straight on.
    pub fn within(mut self, walls: Option<Aabb>) -> Self {
        self.bounds = walls.filter(|_| self.params.walls);
        self
    }

    pub fn reset(&mut self) {
        self.tracks.clear();
    }

    /// Filters the frame's detections: their tracks in the frame's order, then the coasting ones.
    pub fn step(&mut self, frame: &SonarFrame) -> Tracks {
        let tick = frame.stamp.tick;
        let AlphaBetaParams {
            alpha,
            beta,
            gate,
            coast,
            ..
        } = self.params;
        let bounds = self.bounds;
        let (steady_pos, steady_vel) = self.steady;
        let mut out = Vec::with_capacity(frame.detections.len());
        self.scratch.clear();
        for d in &frame.detections {
            let z = v3(d.center);
            let prev = self
                .tracks
                .iter()
                .find(|t| t.id == d.track && tick > t.tick);
            let track = match prev {
                None => Track {
                    id: d.track,
                    center: z,
                    velocity: None,
                    half_extents: v3(d.half_extents),
                    tick,
                    position_var: self.noise_var,
                    velocity_var: VELOCITY_PRIOR_VAR,
                },
                Some(t) => {
                    let dt = (tick - t.tick) as f64;
                    let restart = (
                        z,
                        (z - t.center) / dt,
                        self.noise_var,
                        2.0 * self.noise_var / (dt * dt),
                    );
                    let (x, v, pv, vv) = match t.velocity {
                        None => restart,
                        Some(v) => {
                            let (predicted, v) = advance(t, v, dt, bounds.as_ref());
                            let r = z - predicted;
                            if r.norm() > gate {
                                restart
                            } else {
                                (
                                    predicted + r * alpha,
                                    v + r * (beta / dt),
                                    steady_pos,
                                    steady_vel / (dt * dt),
                                )
                            }
                        }
                    };
                    Track {
                        id: d.track,
                        center: x,
                        velocity: Some(v),
                        half_extents: v3(d.half_extents),
                        tick,
                        position_var: pv,
                        velocity_var: vv,
                    }
                }
            };
            out.push(estimate(&track, 0, None));
            self.scratch.push(track);
        }
        // Tracks missed by this frame live on for `coast` frames.
        let seen = self.scratch.len();
        for t in &self.tracks {
            let age = tick.saturating_sub(t.tick);
            if age <= coast && !self.scratch[..seen].iter().any(|s| s.id == t.id) {
                self.scratch.push(*t);
                out.push(estimate(t, age, bounds.as_ref()));
            }
        }
        std::mem::swap(&mut self.tracks, &mut self.scratch);
        Tracks {
            stamp: frame.stamp,
            tracks: out,
        }
    }
}

/// Steady-state variances (position, velocity at dt = 1) of the filter for measurement noise
/// variance `noise_var`.
fn steady(p: AlphaBetaParams, noise_var: f64) -> (f64, f64) {
    let AlphaBetaParams {
        alpha: a, beta: b, ..
    } = p;
    let d = a * (4.0 - 2.0 * a - b);
    if d <= 0.0 {
        return (noise_var, 2.0 * noise_var);
    }
    (
        noise_var * (2.0 * a * a + 2.0 * b - 3.0 * a * b) / d,
        noise_var * 2.0 * b * b / d,
    )
}

/// Where `t`'s box is `dt` steps after its last centre at velocity `v`, and its velocity
/// then: straight on, or back off the walls of `bounds` ([`Aabb::reflect`]: `dt` steps at an
/// obstacle's speed are far shorter than the world).
fn advance(t: &Track, v: V3, dt: f64, bounds: Option<&Aabb>) -> (V3, V3) {
    let (mut p, mut v) = (t.center + v * dt, v);
    if let Some(b) = bounds {
        b.reflect(&t.half_extents, &mut p, &mut v);
    }
    (p, v)
}

/// The published estimate of `t`, `age` frames after it was last seen.
fn estimate(t: &Track, age: u32, bounds: Option<&Aabb>) -> TrackEstimate {
    let k = age as f64;
    // A detected track publishes its filtered centre exactly.
    let (p, v) = match t.velocity {
        Some(v) if age > 0 => advance(t, v, k, bounds),
        v => (t.center, v.unwrap_or_else(V3::zeros)),
    };
    TrackEstimate {
        id: t.id,
        position: [p.x, p.y, p.z],
        velocity: [v.x, v.y, v.z],
        half_extents: [t.half_extents.x, t.half_extents.y, t.half_extents.z],
        position_var: t.position_var + k * k * t.velocity_var,
        velocity_var: t.velocity_var,
        frames_since_seen: age,
    }
}

/// The tracker node: the sonar frame in, tracks out on `tracker/tracks`; `walls` as for
/// [`AlphaBetaTracker::within`].
pub fn node(
    params: AlphaBetaParams,
    noise_std: f64,
    walls: Option<Aabb>,
) -> crate::plugin::NodeSpec {
    use crate::plugin::{NodeSpec, Port};
    NodeSpec::new(
        "tracker",
        vec![Port::of::<SonarFrame>()],
        Port::of::<Tracks>(),
        move || Box::new(AlphaBetaTracker::new(params, noise_std).within(walls)),
    )
}

impl crate::plugin::Plugin for AlphaBetaTracker {
    fn reset(
        &mut self,
        stamp: auv_schemas::Stamp,
        _seed: u64,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        AlphaBetaTracker::reset(self);
        crate::plugin::Plugin::step(self, stamp, inputs, out)
    }

    fn step(
        &mut self,
        _stamp: auv_schemas::Stamp,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        use auv_schemas::Message;
        *out = Some(AlphaBetaTracker::step(self, inputs.get::<SonarFrame>(0)?).into_any());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_schemas::{Detection, Stamp};

    fn frame(tick: u32, ys: &[(u32, f64)]) -> SonarFrame {
        SonarFrame {
            stamp: Stamp::new(0, 0, tick),
            origin: [0.0; 3],
            detections: ys
                .iter()
                .map(|&(id, y)| Detection {
                    track: id,
                    center: [0.0, y, 6.0],
                    half_extents: [0.5; 3],
                })
                .collect(),
        }
    }

    #[test]
    fn tracks_follow_the_frame_order_then_coast_with_growing_variance() {
        let p = AlphaBetaParams {
            alpha: 0.5,
            beta: 0.2,
            gate: 1.0,
            coast: 2,
            walls: false,
        };
        let mut t = AlphaBetaTracker::new(p, 0.1);
        let a = t.step(&frame(0, &[(2, 10.0), (1, 5.0)]));
        assert_eq!(a.tracks.iter().map(|e| e.id).collect::<Vec<_>>(), [2, 1]);
        assert_eq!(a.tracks[0].velocity, [0.0; 3]);
        assert_eq!(a.tracks[0].velocity_var, VELOCITY_PRIOR_VAR);
        let b = t.step(&frame(1, &[(1, 5.1), (2, 9.9)]));
        assert!(
            (b.tracks[1].velocity[1] + 0.1).abs() < 1e-12,
            "{:?}",
            b.tracks[1]
        );
        assert!((b.tracks[1].velocity_var - 0.02).abs() < 1e-12);
        // Track 1 missed twice: it coasts, its variance grows, then it is dropped.
        let c = t.step(&frame(2, &[(2, 9.8)]));
        assert_eq!(c.tracks.len(), 2);
        assert_eq!(c.tracks[1].id, 1);
        assert_eq!(c.tracks[1].frames_since_seen, 1);
        assert!(c.tracks[1].position_var > b.tracks[0].position_var);
        assert!((c.tracks[1].position[1] - 5.2).abs() < 1e-12);
        t.step(&frame(3, &[(2, 9.7)]));
        let e = t.step(&frame(4, &[(2, 9.6)]));
        assert_eq!(e.tracks.len(), 1, "coasted beyond 2 frames");
        // Steady state: below the measurement's own variance.
        assert!(e.tracks[0].position_var < 0.01 && e.tracks[0].position_var > 0.0);
        t.reset();
        assert_eq!(t.step(&frame(5, &[(2, 9.5)])).tracks[0].velocity, [0.0; 3]);
    }

    #[test]
    fn an_ideal_sonar_gives_zero_variance_once_a_track_has_two_frames() {
        let p = AlphaBetaParams {
            alpha: 0.5,
            beta: 0.2,
            gate: 1.0,
            coast: 0,
            walls: false,
        };
        let mut t = AlphaBetaTracker::new(p, 0.0);
        t.step(&frame(0, &[(1, 5.0)]));
        let b = t.step(&frame(1, &[(1, 5.2)]));
        assert_eq!(b.tracks[0].position_var, 0.0);
        assert_eq!(b.tracks[0].velocity_var, 0.0);
    }

    /// A cube bouncing between the walls of a 4 m box at 0.3 m/step in x and 0.1 in z, seen by
    /// an exact sonar: the obstacle plugin's own motion. The world is 8 m wide in x, and the
    /// cube's `region` its first 4 m. Returns the world, the scene's walls, the frames and the
    /// cube's true velocities.
    fn bouncing_cube(ticks: u32) -> (Aabb, Aabb, Vec<SonarFrame>, Vec<V3>) {
        let scene = crate::scene::Scene::parse(
            r#"
name = "b"
[world]
min = [0, 0, 0]
max = [8, 4, 4]
start = [0.2, 0.2, 0.2]
target = [3, 3, 3]
step_limit = 100
[[obstacle]]
center = [2.0, 2, 2]
half_extents = [0.5, 0.5, 0.5]
motion = { kind = "bounce", velocity = [0.3, 0, 0.1], region_min = [0, 0, 0], region_max = [4, 4, 4] }
"#,
            "b.toml",
        )
        .unwrap();
        let mut o = crate::obstacles::Obstacles::new(&scene);
        let mut truth = vec![o.reset(Stamp::default(), 0)];
        truth.extend((1..ticks).map(|_| o.step(Stamp::default())));
        let frames = truth
            .iter()
            .enumerate()
            .map(|(k, t)| SonarFrame {
                stamp: Stamp::new(0, 0, k as u32),
                origin: [0.0; 3],
                detections: t
                    .obstacles
                    .iter()
                    .map(|o| Detection {
                        track: o.id,
                        center: o.center,
                        half_extents: o.half_extents,
                    })
                    .collect(),
            })
            .collect();
        let velocity = truth.iter().map(|t| v3(t.obstacles[0].velocity)).collect();
        (scene.world, scene.walls().unwrap(), frames, velocity)
    }

    #[test]
    fn with_walls_a_track_follows_a_bounce_at_once() {
        let (world, walls_box, frames, velocity) = bouncing_cube(40);
        let p = AlphaBetaParams {
            alpha: 0.3,
            beta: 0.1,
            gate: 2.5,
            coast: 15,
            walls: true,
        };
        let run = |t: &mut AlphaBetaTracker| -> Vec<f64> {
            frames
                .iter()
                .zip(&velocity)
                .skip(1)
                .map(|(f, v)| (v3(t.step(f).tracks[0].velocity) - v).norm())
                .collect()
        };
        // 40 steps cross the box and back, through 4 bounces off x's walls.
        let bounces = velocity.windows(2).filter(|w| w[0].x != w[1].x).count();
        assert!(bounces >= 3, "{bounces}");
        assert_eq!(walls_box.max.x, 4.0);
        let walls = run(&mut AlphaBetaTracker::new(p, 0.0).within(Some(walls_box)));
        assert!(walls.iter().skip(1).all(|&e| e < 1e-9), "{walls:?}");
        // The same tracker without the walls lags each bounce, by up to the reversal itself.
        let blind = run(
            &mut AlphaBetaTracker::new(AlphaBetaParams { walls: false, ..p }, 0.0)
                .within(Some(walls_box)),
        );
        let worst = blind.iter().cloned().fold(0.0, f64::max);
        assert!(worst > 0.3, "{blind:?}");
        // Reflecting off the world's walls instead of the cube's region misses its bounces.
        let world_walls = run(&mut AlphaBetaTracker::new(p, 0.0).within(Some(world)));
        let worst = world_walls.iter().cloned().fold(0.0, f64::max);
        assert!(worst > 0.3, "{world_walls:?}");
        // Without a box, `walls` has nothing to reflect off.
        let unbounded = run(&mut AlphaBetaTracker::new(p, 0.0));
        assert_eq!(unbounded, blind);
    }
}
