//! Configuration format 1: the world settings as flat top-level keys (`obs_mode`, `shield`,
//! `realistic_sonar`, ...). Format 2 nests them under `world` ([`WorldSettings`]).
//!
//! Two directions, one table of keys:
//! - [`migrate`] rewrites a format-1 table (a checkpoint's `meta.json`, a TOML file, `--set`)
//!   into format 2, so old checkpoints, configuration files and experiment files still load;
//! - [`hash_view`] writes a format-2 configuration as format 1 did whenever the flat keys can
//!   express its world, so the experiment cache keeps its step hashes.

use super::ConfigError;
use auv_plugins::sonar::SonarConfig;
use auv_plugins::world::WorldSettings;
use serde_json::{Map, Value};

/// Format-1 keys that moved into `world`, and their place there.
const MOVED: [(&str, [&str; 2]); 7] = [
    ("obs_mode", ["obs", "mode"]),
    ("obs_k", ["obs", "k"]),
    ("shield", ["obs", "shield"]),
    ("shield_g", ["obs", "shield_g"]),
    ("use_cpm_reward", ["reward", "use_cpm"]),
    ("r2_ratings", ["reward", "rating"]),
    ("cpm_tracker", ["cpm", "tracker"]),
];
/// `realistic_sonar = true` stood for the whole of `SonarConfig::realistic()`.
const REALISTIC_SONAR: &str = "realistic_sonar";

/// Which learner wrote the configuration: format 1 wrote its world keys by different rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flavour {
    Ppo,
    /// DQN and TRPO: no `obs_k`, sonar, R2 ratings or tracker; `shield` only when on.
    Baseline,
}

/// Moves the format-1 world keys of `table` under `world`. A key given both ways is an error.
pub fn migrate(table: &mut Map<String, Value>) -> Result<(), ConfigError> {
    let mut moved = Vec::new();
    for (old, [part, key]) in MOVED {
        if let Some(v) = table.remove(old) {
            moved.push((old, part, key.to_string(), v));
        }
    }
    if let Some(v) = table.remove(REALISTIC_SONAR) {
        let on = v.as_bool().ok_or_else(|| {
            ConfigError::Invalid(format!("{REALISTIC_SONAR} must be true or false, not {v}"))
        })?;
        let sonar = if on {
            SonarConfig::realistic()
        } else {
            SonarConfig::default()
        };
        let Value::Object(fields) = serde_json::to_value(sonar).expect("a sonar serialises") else {
            unreachable!("a struct serialises to an object")
        };
        for (k, v) in fields.into_iter().filter(|(_, v)| !v.is_null()) {
            moved.push((REALISTIC_SONAR, "sonar", k, v));
        }
    }
    if moved.is_empty() {
        return Ok(());
    }
    let world = table
        .entry("world")
        .or_insert_with(|| Value::Object(Map::new()));
    let Value::Object(world) = world else {
        return Err(ConfigError::Invalid("`world` must be a table".into()));
    };
    for (old, name, key, v) in moved {
        let part = world
            .entry(name)
            .or_insert_with(|| Value::Object(Map::new()));
        let Value::Object(part) = part else {
            return Err(ConfigError::Invalid(format!(
                "`world.{name}` must be a table"
            )));
        };
        if part.contains_key(&key) {
            return Err(ConfigError::Invalid(format!(
                "`{old}` and `world.{name}.{key}` both set the same setting: keep `world`'s"
            )));
        }
        part.insert(key, v);
    }
    Ok(())
}

/// The format-1 keys that express `world` for `flavour`, or `None` when they cannot (a setting
/// format 1 had no key for).
fn flat_keys(world: &WorldSettings, flavour: Flavour) -> Option<Map<String, Value>> {
    let paper = WorldSettings::default();
    let mut flat = Map::new();
    flat.insert(
        "obs_mode".into(),
        serde_json::to_value(world.obs.mode).ok()?,
    );
    if let Some(g) = world.obs.shield_g {
        flat.insert("shield_g".into(), g.into());
    }
    flat.insert("use_cpm_reward".into(), world.reward.use_cpm.into());
    match flavour {
        Flavour::Ppo => {
            flat.insert("obs_k".into(), world.obs.k.into());
            flat.insert("shield".into(), world.obs.shield.into());
            if world.sonar == SonarConfig::realistic() {
                flat.insert(REALISTIC_SONAR.into(), true.into());
            }
            if world.reward.rating != paper.reward.rating {
                flat.insert(
                    "r2_ratings".into(),
                    serde_json::to_value(world.reward.rating).ok()?,
                );
            }
            if !world.cpm.tracker.is_paper() {
                flat.insert(
                    "cpm_tracker".into(),
                    serde_json::to_value(world.cpm.tracker).ok()?,
                );
            }
        }
        Flavour::Baseline => {
            if world.obs.shield {
                flat.insert("shield".into(), true.into());
            }
        }
    }
    // Expressible only if the flat keys rebuild this very world.
    (world_of(flat.clone()).ok()? == *world).then_some(flat)
}

/// The world that the format-1 keys in `flat` give on the paper's defaults.
fn world_of(mut flat: Map<String, Value>) -> Result<WorldSettings, ConfigError> {
    migrate(&mut flat)?;
    let mut world = serde_json::to_value(WorldSettings::default()).expect("a world serialises");
    merge(&mut world, flat.remove("world").unwrap_or(Value::Null));
    serde_json::from_value(world).map_err(|e| ConfigError::Invalid(e.to_string()))
}

/// `top` over `base`, table by table.
fn merge(base: &mut Value, top: Value) {
    match (base, top) {
        (Value::Object(b), Value::Object(t)) => {
            for (k, v) in t {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (_, Value::Null) => {}
        (slot, v) => *slot = v,
    }
}

/// `config` (a format-2 configuration as JSON) as format 1 wrote it, when its world fits the
/// flat keys; otherwise unchanged.
pub fn hash_view(mut config: Value, flavour: Flavour) -> Value {
    let Some(obj) = config.as_object_mut() else {
        return config;
    };
    let Some(world) = obj
        .get("world")
        .and_then(|w| serde_json::from_value::<WorldSettings>(w.clone()).ok())
    else {
        return config;
    };
    if let Some(flat) = flat_keys(&world, flavour) {
        obj.remove("world");
        obj.extend(flat);
    }
    config
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_plugins::cpm::Tracker;
    use auv_schemas::ObsMode;

    #[test]
    fn every_flat_key_lands_in_the_world() {
        let flat = serde_json::json!({
            "obs_mode": "rich", "obs_k": 5, "shield": true, "shield_g": -0.7,
            "use_cpm_reward": false, "r2_ratings": [0.2, 0.1, -1.0, -3.0],
            "cpm_tracker": "filtered", "realistic_sonar": true,
        });
        let w = world_of(flat.as_object().unwrap().clone()).unwrap();
        assert_eq!(w.obs.mode, ObsMode::Rich);
        assert_eq!(
            (w.obs.k, w.obs.shield, w.obs.shield_g),
            (5, true, Some(-0.7))
        );
        assert!(!w.reward.use_cpm);
        assert_eq!(w.reward.rating, [0.2, 0.1, -1.0, -3.0]);
        assert_eq!(w.cpm.tracker, Tracker::FILTERED);
        assert_eq!(w.sonar, SonarConfig::realistic());
    }

    #[test]
    fn a_setting_given_both_ways_is_an_error() {
        let mut t = serde_json::json!({"shield": true, "world": {"obs": {"shield": false}}});
        let e = migrate(t.as_object_mut().unwrap()).unwrap_err().to_string();
        assert!(e.contains("shield") && e.contains("world"), "{e}");
    }

    #[test]
    fn the_hash_view_is_format_1_where_it_can_be() {
        let mut w = WorldSettings::default();
        w.obs.mode = ObsMode::Rich;
        w.obs.shield = true;
        w.sonar = SonarConfig::realistic();
        let cfg = serde_json::json!({"lr": 1e-3, "world": w});
        let v = hash_view(cfg.clone(), Flavour::Ppo);
        assert_eq!(v["realistic_sonar"], true);
        assert_eq!(v["obs_mode"], "rich");
        assert!(v.get("world").is_none());
        // Baselines had no sonar key: their view keeps the world.
        assert!(hash_view(cfg, Flavour::Baseline).get("world").is_some());
        // A constant format 1 could not set keeps the world too.
        w.cpm.gamma = 0.9;
        let v = hash_view(serde_json::json!({"world": w}), Flavour::Ppo);
        assert_eq!(v["world"]["cpm"]["gamma"], 0.9);
    }
}
