//! Scenes as data: the world box, start, target and obstacles with their motion laws (SPEC §3).
//!
//! A scene is a TOML file. The three scenes of the paper ship built in (`basic`,
//! `multi-dynamic`, `random`) together with small and hard extras; any other name is read as a
//! path. `docs/guide/scenes.md` describes the format.

use crate::geometry::{lattice_from_metres, v3, Aabb, LATTICE_M, V3};
use serde::Deserialize;
use std::path::Path;

/// Built-in scenes: (name, file contents).
pub const BUILTIN: &[(&str, &str)] = &[
    ("basic", include_str!("../../scenes/basic.toml")),
    (
        "multi-dynamic",
        include_str!("../../scenes/multi-dynamic.toml"),
    ),
    ("random", include_str!("../../scenes/random.toml")),
    ("dense", include_str!("../../scenes/dense.toml")),
    ("corridor", include_str!("../../scenes/corridor.toml")),
];

#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("cannot read scene file {file}: {source}")]
    Io {
        file: String,
        source: std::io::Error,
    },
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    #[error("{file}: field `{field}`: {problem}")]
    Invalid {
        file: String,
        field: String,
        problem: String,
    },
    #[error("unknown scene `{0}`: not a built-in scene ({1}) and no such file")]
    Unknown(String, String),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    name: String,
    #[serde(default)]
    description: String,
    world: WorldFile,
    #[serde(default, rename = "obstacle")]
    obstacles: Vec<ObstacleFile>,
    random: Option<RandomFile>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct WorldFile {
    min: [f64; 3],
    max: [f64; 3],
    start: [f64; 3],
    target: [f64; 3],
    #[serde(default = "default_radius")]
    auv_radius: f64,
    /// Step limit sigma = lambda * l * w * h (eq 23), unless `step_limit` is given.
    #[serde(default = "default_lambda")]
    lambda: f64,
    step_limit: Option<u32>,
    #[serde(default)]
    fixed_phase: bool,
}

fn default_radius() -> f64 {
    0.5
}
fn default_lambda() -> f64 {
    0.1
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObstacleFile {
    center: [f64; 3],
    half_extents: [f64; 3],
    #[serde(default)]
    motion: MotionFile,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
enum MotionFile {
    #[default]
    Static,
    /// Round trip between `center` and `to`.
    Shuttle { to: [f64; 3], speed: f64 },
    Bounce {
        velocity: [f64; 3],
        region_min: Option<[f64; 3]>,
        region_max: Option<[f64; 3]>,
    },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RandomFile {
    count: usize,
    half_extents: [f64; 3],
    center_min: [f64; 3],
    center_max: [f64; 3],
    speed: [f64; 2],
    #[serde(default = "default_clearance")]
    clearance: f64,
}

fn default_clearance() -> f64 {
    5.0
}

/// How an obstacle moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    Static,
    /// Uniform round trip between `from` and `to` at `speed` m/step.
    Shuttle {
        from: V3,
        to: V3,
        speed: f64,
    },
    /// Constant velocity, reflected at the faces of `region` (the world box by default).
    Bounce {
        velocity: V3,
        region: Aabb,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleSpec {
    pub center: V3,
    pub half_extents: V3,
    pub motion: Motion,
}

/// Random obstacle generation, drawn per episode from the seed.
#[derive(Debug, Clone, PartialEq)]
pub struct RandomSpec {
    pub count: usize,
    pub half_extents: V3,
    pub center_region: Aabb,
    pub speed: [f64; 2],
    pub clearance: f64,
}

/// A validated scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub name: String,
    pub description: String,
    pub world: Aabb,
    pub start: [i32; 3],
    pub target: [i32; 3],
    pub auv_radius: f64,
    pub step_limit: u32,
    /// Shuttles start at `from` heading to `to` (the paper's literal scene) instead of a seeded phase.
    pub fixed_phase: bool,
    pub obstacles: Vec<ObstacleSpec>,
    pub random: Option<RandomSpec>,
    /// The TOML text the scene was parsed from: how a world travels to another process.
    pub source: String,
}

impl Scene {
    /// A built-in scene by name, or a scene file by path.
    pub fn load(name_or_path: &str) -> Result<Scene, SceneError> {
        if let Some((_, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Scene::parse(text, &format!("<built-in {name_or_path}>"));
        }
        let path = Path::new(name_or_path);
        if !path.exists() {
            let names: Vec<&str> = BUILTIN.iter().map(|(n, _)| *n).collect();
            return Err(SceneError::Unknown(name_or_path.into(), names.join(", ")));
        }
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            file: name_or_path.into(),
            source,
        })?;
        Scene::parse(&text, name_or_path)
    }

    pub fn builtin_names() -> impl Iterator<Item = &'static str> {
        BUILTIN.iter().map(|(n, _)| *n)
    }

    /// Parses and validates scene text; `file` names the source in errors.
    pub fn parse(text: &str, file: &str) -> Result<Scene, SceneError> {
        let raw: SceneFile = toml::from_str(text).map_err(|e| SceneError::Parse {
            file: file.into(),
            message: e.to_string().trim_end().into(),
        })?;
        let invalid = |field: &str, problem: String| SceneError::Invalid {
            file: file.into(),
            field: field.into(),
            problem,
        };
        let finite = |field: &str, xs: &[f64]| {
            if xs.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(invalid(field, "must be finite numbers".into()))
            }
        };
        let w = &raw.world;
        for (f, xs) in [
            ("world.min", &w.min),
            ("world.max", &w.max),
            ("world.start", &w.start),
            ("world.target", &w.target),
        ] {
            finite(f, xs)?;
        }
        let world = Aabb {
            min: v3(w.min),
            max: v3(w.max),
        };
        if (0..3).any(|i| world.max[i] <= world.min[i]) {
            return Err(invalid(
                "world.max",
                format!(
                    "{:?} must exceed world.min {:?} on every axis",
                    w.max, w.min
                ),
            ));
        }
        let on_lattice = |field: &str, p: [f64; 3]| {
            let v = v3(p);
            if !world.contains(&v) {
                return Err(invalid(field, format!("{p:?} is outside the world box")));
            }
            lattice_from_metres(&v)
                .ok_or_else(|| invalid(field, format!("{p:?} is not on the {LATTICE_M} m lattice")))
        };
        let start = on_lattice("world.start", w.start)?;
        let target = on_lattice("world.target", w.target)?;
        if start == target {
            return Err(invalid("world.target", "equals world.start".into()));
        }
        if !(w.auv_radius.is_finite() && w.auv_radius > 0.0) {
            return Err(invalid(
                "world.auv_radius",
                format!("{} must be > 0", w.auv_radius),
            ));
        }
        let size = world.size();
        let step_limit = match w.step_limit {
            Some(0) => return Err(invalid("world.step_limit", "must be > 0".into())),
            Some(n) => n,
            None => {
                if !(w.lambda.is_finite() && w.lambda > 0.0) {
                    return Err(invalid("world.lambda", format!("{} must be > 0", w.lambda)));
                }
                (w.lambda * size.x * size.y * size.z).floor() as u32
            }
        };
        let min_steps = (0..3)
            .map(|i| (target[i] - start[i]).unsigned_abs())
            .sum::<u32>();
        if step_limit < min_steps {
            return Err(invalid(
                "world.step_limit",
                format!(
                    "{step_limit} steps cannot reach the target ({min_steps} lattice steps away)"
                ),
            ));
        }

        let mut obstacles = Vec::with_capacity(raw.obstacles.len());
        for (i, o) in raw.obstacles.iter().enumerate() {
            let field = |f: &str| format!("obstacle[{i}].{f}");
            finite(&field("center"), &o.center)?;
            finite(&field("half_extents"), &o.half_extents)?;
            if o.half_extents.iter().any(|h| *h <= 0.0) {
                return Err(invalid(
                    &field("half_extents"),
                    format!("{:?} must be > 0", o.half_extents),
                ));
            }
            let motion = match &o.motion {
                MotionFile::Static => Motion::Static,
                MotionFile::Shuttle { to, speed } => {
                    finite(&field("motion.to"), to)?;
                    if !(speed.is_finite() && *speed > 0.0) {
                        return Err(invalid(
                            &field("motion.speed"),
                            format!("{speed} must be > 0 (m/step)"),
                        ));
                    }
                    if v3(*to) == v3(o.center) {
                        return Err(invalid(
                            &field("motion.to"),
                            "equals the centre: the path is empty".into(),
                        ));
                    }
                    Motion::Shuttle {
                        from: v3(o.center),
                        to: v3(*to),
                        speed: *speed,
                    }
                }
                MotionFile::Bounce {
                    velocity,
                    region_min,
                    region_max,
                } => {
                    finite(&field("motion.velocity"), velocity)?;
                    let region = Aabb {
                        min: region_min.map(v3).unwrap_or(world.min),
                        max: region_max.map(v3).unwrap_or(world.max),
                    };
                    let he = v3(o.half_extents);
                    if (0..3).any(|k| region.max[k] - region.min[k] <= 2.0 * he[k]) {
                        return Err(invalid(
                            &field("motion"),
                            "bounce region is smaller than the obstacle".into(),
                        ));
                    }
                    Motion::Bounce {
                        velocity: v3(*velocity),
                        region,
                    }
                }
            };
            obstacles.push(ObstacleSpec {
                center: v3(o.center),
                half_extents: v3(o.half_extents),
                motion,
            });
        }

        let random = match &raw.random {
            None => None,
            Some(r) => {
                finite("random.half_extents", &r.half_extents)?;
                finite("random.center_min", &r.center_min)?;
                finite("random.center_max", &r.center_max)?;
                if r.half_extents.iter().any(|h| *h <= 0.0) {
                    return Err(invalid("random.half_extents", "must be > 0".into()));
                }
                let region = Aabb {
                    min: v3(r.center_min),
                    max: v3(r.center_max),
                };
                if (0..3).any(|i| region.max[i] < region.min[i]) {
                    return Err(invalid(
                        "random.center_max",
                        "must be >= random.center_min".into(),
                    ));
                }
                if !world.contains(&region.min) || !world.contains(&region.max) {
                    return Err(invalid(
                        "random.center_min",
                        "the centre region must lie inside the world box".into(),
                    ));
                }
                if !(r.speed[0] >= 0.0 && r.speed[1] >= r.speed[0] && r.speed[1].is_finite()) {
                    return Err(invalid(
                        "random.speed",
                        format!("{:?} must be [lo, hi] with 0 <= lo <= hi", r.speed),
                    ));
                }
                if !(r.clearance.is_finite() && r.clearance >= 0.0) {
                    return Err(invalid("random.clearance", "must be >= 0".into()));
                }
                if r.count > 256 {
                    return Err(invalid(
                        "random.count",
                        format!("{} is more than 256", r.count),
                    ));
                }
                Some(RandomSpec {
                    count: r.count,
                    half_extents: v3(r.half_extents),
                    center_region: region,
                    speed: r.speed,
                    clearance: r.clearance,
                })
            }
        };

        Ok(Scene {
            name: raw.name,
            description: raw.description,
            world,
            start,
            target,
            auv_radius: w.auv_radius,
            step_limit,
            fixed_phase: w.fixed_phase,
            obstacles,
            random,
            source: text.to_string(),
        })
    }

    /// Minimum number of lattice moves from start to target (the path-efficiency denominator).
    pub fn min_steps(&self) -> u32 {
        (0..3)
            .map(|i| (self.target[i] - self.start[i]).unsigned_abs())
            .sum()
    }

    pub fn start_m(&self) -> V3 {
        crate::geometry::metres_from_lattice(self.start)
    }

    pub fn target_m(&self) -> V3 {
        crate::geometry::metres_from_lattice(self.target)
    }

    /// The world diagonal, used to normalise distances.
    pub fn diagonal(&self) -> f64 {
        self.world.size().norm()
    }

    /// The one box a tracker with `walls` reflects every prediction off: the region the
    /// bouncing obstacles reflect off (the world box when none bounces), provided they all
    /// share it and every other obstacle stays inside it. A tracker cannot tell which obstacle
    /// a track is, so a scene with two bounce regions, or with an obstacle outside the region,
    /// has no such box.
    pub fn walls(&self) -> Result<Aabb, String> {
        let mut walls = self.random.as_ref().map(|_| self.world);
        for (i, o) in self.obstacles.iter().enumerate() {
            if let Motion::Bounce { region, .. } = o.motion {
                match walls {
                    None => walls = Some(region),
                    Some(w) if w == region => {}
                    Some(w) => {
                        return Err(format!(
                            "obstacle[{i}] bounces in {}, another obstacle in {}",
                            show_box(&region),
                            show_box(&w)
                        ))
                    }
                }
            }
        }
        let walls = walls.unwrap_or(self.world);
        let inside = |c: &V3, h: &V3| walls.contains(&(c - h)) && walls.contains(&(c + h));
        for (i, o) in self.obstacles.iter().enumerate() {
            let ends = match o.motion {
                Motion::Static => [o.center, o.center],
                Motion::Shuttle { from, to, .. } => [from, to],
                Motion::Bounce { .. } => continue,
            };
            if !ends.iter().all(|c| inside(c, &o.half_extents)) {
                return Err(format!(
                    "obstacle[{i}] leaves {}, the box the bouncing obstacles reflect off",
                    show_box(&walls)
                ));
            }
        }
        Ok(walls)
    }
}

fn show_box(b: &Aabb) -> String {
    let p = |v: &V3| format!("[{}, {}, {}]", v.x, v.y, v.z);
    format!("{} to {}", p(&b.min), p(&b.max))
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = r#"
name = "t"
[world]
min = [-3, -1, 0]
max = [3, 11, 6]
start = [0, 0, 3]
target = [0, 8, 3]
step_limit = 200
[[obstacle]]
center = [0, 4, 3]
half_extents = [0.8, 0.8, 0.8]
motion = { kind = "shuttle", to = [2, 4, 3], speed = 0.05 }
"#;

    #[test]
    fn builtin_scenes_parse() {
        for name in Scene::builtin_names() {
            let s = Scene::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(s.name, name);
        }
        let basic = Scene::load("basic").unwrap();
        assert_eq!(basic.step_limit, 1386);
        assert_eq!(basic.min_steps(), 250);
    }

    #[test]
    fn a_valid_scene_parses() {
        let s = Scene::parse(OK, "t.toml").unwrap();
        assert_eq!(s.start, [0, 0, 15]);
        assert_eq!(s.target, [0, 40, 15]);
        assert!(matches!(s.obstacles[0].motion, Motion::Shuttle { .. }));
    }

    fn err(text: &str) -> String {
        Scene::parse(text, "bad.toml").unwrap_err().to_string()
    }

    #[test]
    fn errors_name_the_file_the_field_and_the_problem() {
        let e = err(&OK.replace("target = [0, 8, 3]", "target = [0, 8.1, 3]"));
        assert!(
            e.contains("bad.toml") && e.contains("world.target") && e.contains("lattice"),
            "{e}"
        );
        let e = err(&OK.replace("speed = 0.05", "speed = -1"));
        assert!(
            e.contains("obstacle[0].motion.speed") && e.contains("> 0"),
            "{e}"
        );
        let e = err(&OK.replace("half_extents", "half_extent"));
        assert!(e.contains("bad.toml") && e.contains("half_extent"), "{e}");
        let e = err(&OK.replace("start = [0, 0, 3]", "start = [0, 0, 30]"));
        assert!(e.contains("world.start") && e.contains("outside"), "{e}");
        let e = err(&OK.replace("step_limit = 200", "step_limit = 10"));
        assert!(e.contains("world.step_limit"), "{e}");
        let e = err("name = ");
        assert!(e.contains("bad.toml"), "{e}");
        let e = Scene::load("no-such-scene").unwrap_err().to_string();
        assert!(
            e.contains("no-such-scene") && e.contains("multi-dynamic"),
            "{e}"
        );
    }

    #[test]
    fn the_walls_are_the_one_box_every_bounce_reflects_off() {
        // Every shipped scene's obstacles stay in its world box, which the random ones bounce off.
        for name in Scene::builtin_names() {
            let s = Scene::load(name).unwrap();
            assert_eq!(s.walls(), Ok(s.world), "{name}");
        }
        let bounce = |region: &str| {
            format!(
                "\n[[obstacle]]\ncenter = [0, 6, 3]\nhalf_extents = [0.5, 0.5, 0.5]\n\
                 motion = {{ kind = \"bounce\", velocity = [0.1, 0, 0]{region} }}\n"
            )
        };
        let small = ", region_min = [-3, 2, 0], region_max = [3, 11, 6]";
        let s = Scene::parse(&(OK.to_string() + &bounce(small)), "t.toml").unwrap();
        assert_eq!(s.walls().unwrap().min, v3([-3.0, 2.0, 0.0]));
        // A second region, or an obstacle outside the one region, leaves no single box.
        let two = OK.to_string() + &bounce(small) + &bounce("");
        let e = Scene::parse(&two, "t.toml").unwrap().walls().unwrap_err();
        assert!(e.contains("obstacle[2] bounces in"), "{e}");
        let outside = ", region_min = [-3, 5, 0], region_max = [3, 11, 6]";
        let e = Scene::parse(&(OK.to_string() + &bounce(outside)), "t.toml")
            .unwrap()
            .walls()
            .unwrap_err();
        assert!(e.contains("obstacle[0] leaves"), "{e}");
    }
}
