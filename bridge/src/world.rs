//! One world, verified: the master serves the world it runs, and every peer checks its own.
//!
//! A peer that computes for another world than the master's (another shield threshold,
//! another reward, another scene) produces outputs for another problem, and nothing in the
//! messages shows it. So the master answers queries on `auv/<sim>/world` ([`keys::WORLD`])
//! with the whole [`SimConfig`] and the SHA-256 digest of its canonical CBOR encoding
//! ([`canonical`]: the fields in declaration order, as the world's serde form gives them; the
//! scene as the TOML text it was parsed from). It serves it before it announces itself, so a
//! peer that sees the master's `@alive` token can fetch it.
//!
//! - A peer started with a world (`auv plugin`, the agent with world flags or a checkpoint)
//!   fetches the master's and refuses to start when they differ, naming the first field that
//!   does ([`WorldCheckError::Differs`]).
//! - An agent started without any world flag takes the master's ([`fetch`]).
//! - A driver may fetch it to learn the sonar's range (`sonar.range`) and the tick's length.
//!
//! Fail safe: a master that serves no world within the timeout, a payload that does not
//! decode, or a digest that does not match its content is an error, never a pass.

use crate::bus::{Bus, BusError, Token};
use crate::sim::SimConfig;
use auv_schemas::keys;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::time::{Duration, Instant};

/// The version of the served world's envelope.
pub const WORLD_VERSION: u32 = 1;

/// A served world above this size is refused before it is decoded.
pub const MAX_WORLD_BYTES: usize = 1 << 20;

/// What the master serves on `auv/<sim>/world` (`world-served` in `schemas/schema.cddl`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServedWorld {
    pub v: u32,
    /// Lower-case hex SHA-256 of [`canonical`]`(world)`.
    pub digest: String,
    pub world: SimConfig,
}

/// Why a peer's world could not be checked against the master's, or did not match.
#[derive(Debug, thiserror::Error)]
pub enum WorldCheckError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(
        "the master serves no world on `{key}` (waited {waited:?}): it is not running, or it \
         cannot reach this process's queries"
    )]
    NotServed { key: String, waited: Duration },
    #[error("the world served on `{key}` is refused: {detail}")]
    Malformed { key: String, detail: String },
    #[error(
        "this {who} was started with another world than the master runs: `{field}` is {mine} \
         here and {master} on the master (start it with the master's settings, or, for an \
         agent, with no world flags to take the master's)"
    )]
    Differs {
        who: String,
        field: String,
        mine: String,
        master: String,
    },
}

/// The canonical CBOR encoding of a world: what its digest is taken over.
pub fn canonical(world: &SimConfig) -> Vec<u8> {
    cbor4ii::serde::to_vec(Vec::new(), world).expect("a world serialises")
}

/// Lower-case hex SHA-256 of the canonical encoding.
pub fn digest(world: &SimConfig) -> String {
    Sha256::digest(canonical(world))
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The payload the master serves.
pub fn encode(world: &SimConfig) -> Vec<u8> {
    let served = ServedWorld {
        v: WORLD_VERSION,
        digest: digest(world),
        world: world.clone(),
    };
    cbor4ii::serde::to_vec(Vec::new(), &served).expect("a world serialises")
}

/// Decodes and checks a served world: size, envelope version, the world's own validation
/// (it parses its scene and checks every setting), and the digest against the content.
pub fn decode(bytes: &[u8]) -> Result<SimConfig, String> {
    if bytes.len() > MAX_WORLD_BYTES {
        return Err(format!(
            "{} bytes, above the limit of {MAX_WORLD_BYTES}",
            bytes.len()
        ));
    }
    let served: ServedWorld = cbor4ii::serde::from_slice(bytes).map_err(|e| e.to_string())?;
    if served.v != WORLD_VERSION {
        return Err(format!(
            "envelope version {}, this build reads {WORLD_VERSION}",
            served.v
        ));
    }
    let want = digest(&served.world);
    if served.digest != want {
        return Err(format!(
            "digest {} does not match its content ({want})",
            served.digest
        ));
    }
    Ok(served.world)
}

/// Serves `world` on `auv/<sim>/world` until the token is dropped.
pub fn serve(bus: &Bus, world: &SimConfig) -> Result<Token, BusError> {
    bus.transport().serve(&bus.key(keys::WORLD), encode(world))
}

/// The master's world, waiting up to `timeout` for it to be served.
pub fn fetch(bus: &Bus, timeout: Duration) -> Result<SimConfig, WorldCheckError> {
    let key = bus.key(keys::WORLD);
    let start = Instant::now();
    let bytes =
        bus.transport()
            .fetch(&key, timeout)?
            .ok_or_else(|| WorldCheckError::NotServed {
                key: key.clone(),
                waited: start.elapsed(),
            })?;
    decode(&bytes).map_err(|detail| WorldCheckError::Malformed { key, detail })
}

/// Fetches the master's world and checks that `mine` is the same; `who` names this process
/// in the error ("agent", "plugin peer cpm").
pub fn verify(
    bus: &Bus,
    mine: &SimConfig,
    who: &str,
    timeout: Duration,
) -> Result<(), WorldCheckError> {
    let master = fetch(bus, timeout)?;
    match first_difference(mine, &master) {
        None => Ok(()),
        Some((field, mine, master)) => Err(WorldCheckError::Differs {
            who: who.into(),
            field,
            mine,
            master,
        }),
    }
}

/// The first field in which two worlds differ, with both values: `None` when they are equal.
/// The scene is named by its name (and said to differ in its file when the names agree).
pub fn first_difference(a: &SimConfig, b: &SimConfig) -> Option<(String, String, String)> {
    // The same bytes are the same digest: the one test of sameness.
    if canonical(a) == canonical(b) {
        return None;
    }
    if a.scene.source != b.scene.source {
        let (x, y) = (&a.scene.name, &b.scene.name);
        return Some(if x != y {
            ("scene".into(), format!("`{x}`"), format!("`{y}`"))
        } else {
            (
                "scene".into(),
                format!("`{x}` (another file)"),
                format!("`{y}`"),
            )
        });
    }
    let va = serde_json::to_value(a).expect("a world serialises");
    let vb = serde_json::to_value(b).expect("a world serialises");
    let mut path = Vec::new();
    diff(&va, &vb, &mut path).or_else(|| Some(("world".into(), "?".into(), "?".into())))
}

fn diff(
    a: &serde_json::Value,
    b: &serde_json::Value,
    path: &mut Vec<String>,
) -> Option<(String, String, String)> {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                path.push(k.clone());
                let (u, v) = (
                    x.get(k).unwrap_or(&Value::Null),
                    y.get(k).unwrap_or(&Value::Null),
                );
                if let Some(d) = diff(u, v, path) {
                    return Some(d);
                }
                path.pop();
            }
            None
        }
        _ if a == b => None,
        _ => Some((path.join("."), short(a), short(b))),
    }
}

fn short(v: &serde_json::Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 80 {
        format!("{}…", s.chars().take(80).collect::<String>())
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_plugins::scene::Scene;

    fn world() -> SimConfig {
        SimConfig::new(Scene::load("multi-dynamic").unwrap())
    }

    #[test]
    fn a_served_world_comes_back_equal_with_its_digest() {
        let mut w = world();
        w.obs.shield = true;
        w.obs.shield_g = Some(-0.8);
        let back = decode(&encode(&w)).unwrap();
        assert_eq!(back, w);
        assert_eq!(digest(&back), digest(&w));
        assert_eq!(digest(&w).len(), 64);
        assert_ne!(digest(&w), digest(&world()));
    }

    /// The payload follows `world-served` of `schemas/schema.cddl`, and its digest is that of
    /// the `world` item's bytes as they stand in it, so a reader in another language can check
    /// it without re-encoding.
    #[test]
    fn the_served_world_matches_the_published_cddl_and_its_digest_its_bytes() {
        let mut w = world();
        w.sonar = auv_plugins::sonar::SonarConfig::realistic();
        w.obs.shield = true;
        let bytes = encode(&w);
        let cddl = format!(
            "root = world-served\n{}",
            include_str!("../../schemas/schema.cddl")
        );
        cddl::validate_cbor_from_slice(&cddl, &bytes, None)
            .unwrap_or_else(|e| panic!("world-served does not match schema.cddl: {e}"));
        let inner = canonical(&w);
        assert!(bytes.windows(inner.len()).any(|x| x == inner.as_slice()));
        assert!(
            bytes.ends_with(&inner),
            "`world` is the payload's last item"
        );
    }

    #[test]
    fn a_digest_that_does_not_match_its_world_is_refused() {
        let w = world();
        let mut forged = ServedWorld {
            v: WORLD_VERSION,
            digest: digest(&w),
            world: w,
        };
        forged.world.reward.rating[3] = -3.0;
        let bytes = cbor4ii::serde::to_vec(Vec::new(), &forged).unwrap();
        let e = decode(&bytes).unwrap_err();
        assert!(e.contains("does not match"), "{e}");
        forged.world = world();
        forged.v = 2;
        let bytes = cbor4ii::serde::to_vec(Vec::new(), &forged).unwrap();
        assert!(decode(&bytes).unwrap_err().contains("version 2"));
        assert!(decode(b"\xff\x00garbage").is_err());
        assert!(decode(&vec![0u8; MAX_WORLD_BYTES + 1])
            .unwrap_err()
            .contains("above the limit"));
    }

    #[test]
    fn the_first_difference_names_the_field_and_both_values() {
        let a = world();
        assert_eq!(first_difference(&a, &a.clone()), None);
        let mut b = a.clone();
        b.obs.shield_g = Some(-0.8);
        let (field, mine, master) = first_difference(&a, &b).unwrap();
        assert_eq!(field, "obs.shield_g");
        assert_eq!((mine.as_str(), master.as_str()), ("null", "-0.8"));
        let mut c = a.clone();
        c.reward.rating = [0.2, 0.1, -1.0, -3.0];
        assert_eq!(first_difference(&a, &c).unwrap().0, "reward.rating");
        let d = SimConfig::new(Scene::load("random").unwrap());
        let (field, mine, master) = first_difference(&a, &d).unwrap();
        assert_eq!(field, "scene");
        assert_eq!(
            (mine.as_str(), master.as_str()),
            ("`multi-dynamic`", "`random`")
        );
    }

    #[test]
    fn the_world_is_served_and_fetched_in_process() {
        let t: std::sync::Arc<dyn crate::bus::Transport> =
            std::sync::Arc::new(crate::bus::inproc::InProcess::new());
        let bus = Bus::new(t, "world-test").unwrap();
        let w = world();
        assert!(matches!(
            fetch(&bus, Duration::from_millis(20)),
            Err(WorldCheckError::NotServed { .. })
        ));
        let token = serve(&bus, &w).unwrap();
        assert_eq!(fetch(&bus, Duration::from_secs(1)).unwrap(), w);
        let mut other = w.clone();
        other.obs.shield = true;
        let e = verify(&bus, &other, "agent", Duration::from_secs(1))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`obs.shield` is true here and false on the master"),
            "{e}"
        );
        drop(token);
        assert!(fetch(&bus, Duration::from_millis(20)).is_err());
    }
}
