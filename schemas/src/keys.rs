//! Key expressions of the co-simulation bus.
//!
//! Every channel of simulation `<sim>` lives under `auv/<sim>/`. A peer announces itself with a
//! liveliness token `auv/<sim>/@alive/<name>/<incarnation>` (the incarnation tells a restarted
//! peer from its predecessor; an external driver may declare `auv/<sim>/@alive/<name>` without
//! it), then `auv/<sim>/@ready/<name>/<incarnation>` once it sees everyone it talks to; on Zenoh
//! it acknowledges each `@alive` token it sees with `auv/<sim>/@seen/<me>/<name>/<incarnation>`.
//! Match tokens with `**` ([`alive_all`]). The master waits on tokens, never on sleeps. An
//! external driver replacing node `<node>` announces `auv/<sim>/@alive/<node>-driver`
//! (`docs/drivers.md`).
//!
//! | channel          | key                         | message                    |
//! |------------------|-----------------------------|----------------------------|
//! | control          | `auv/<sim>/control`         | [`crate::Control`]         |
//! | action           | `auv/<sim>/action`          | [`crate::ActionMsg`]       |
//! | vehicle pose     | `auv/<sim>/vehicle/pose`    | [`crate::Pose`]            |
//! | obstacle truth   | `auv/<sim>/obstacles/truth` | [`crate::ObstacleTruth`]   |
//! | sonar frame      | `auv/<sim>/sonar/frame`     | [`crate::SonarFrame`]      |
//! | tracks           | `auv/<sim>/tracker/tracks`  | [`crate::Tracks`]          |
//! | CPM ratings      | `auv/<sim>/cpm/ratings`     | [`crate::CpmRatings`]      |
//! | reward           | `auv/<sim>/reward`          | [`crate::RewardMsg`]       |
//! | observation      | `auv/<sim>/obs`             | [`crate::ObservationMsg`]  |
//!
//! Beside the data channels, the master answers queries on `auv/<sim>/world` ([`WORLD`]) with
//! the world it runs (`world-served` in `schemas/schema.cddl`), which every peer checks its
//! own against before it declares itself ready.

pub const CONTROL: &str = "control";
pub const ACTION: &str = "action";
/// Wall-clock mode: the actions the master decided (the agent's in time, or none on a held
/// tick), the only actions the vehicle then reads.
pub const ACTION_LOCKSTEP: &str = "action/lockstep";
pub const POSE: &str = "vehicle/pose";
pub const TRUTH: &str = "obstacles/truth";
pub const SONAR: &str = "sonar/frame";
pub const TRACKS: &str = "tracker/tracks";
pub const CPM: &str = "cpm/ratings";
pub const REWARD: &str = "reward";
pub const OBS: &str = "obs";
/// Not a data channel: the world the master runs, served to every peer that asks.
pub const WORLD: &str = "world";

/// All data channels, in tick order.
pub const CHANNELS: [&str; 9] = [
    CONTROL, POSE, TRUTH, SONAR, TRACKS, CPM, REWARD, OBS, ACTION,
];

/// `auv/<sim>/<channel>`.
pub fn key(sim: &str, channel: &str) -> String {
    format!("auv/{sim}/{channel}")
}

/// The prefix of one peer's liveliness tokens, `auv/<sim>/@alive/<plugin>`; the token itself
/// has one more segment, its incarnation.
pub fn alive(sim: &str, plugin: &str) -> String {
    format!("auv/{sim}/@alive/{plugin}")
}

/// Matches every liveliness token of a simulation (with or without an incarnation).
pub fn alive_all(sim: &str) -> String {
    format!("auv/{sim}/@alive/**")
}

/// True when `sim` can be embedded in a key expression without wildcards or separators.
pub fn is_valid_sim_name(sim: &str) -> bool {
    !sim.is_empty()
        && sim
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_scoped_by_simulation() {
        assert_eq!(key("s1", SONAR), "auv/s1/sonar/frame");
        assert_eq!(alive("s1", "cpm"), "auv/s1/@alive/cpm");
        assert!(is_valid_sim_name("train-0"));
        assert!(!is_valid_sim_name("a/b"));
        assert!(!is_valid_sim_name("*"));
        assert!(!is_valid_sim_name(""));
    }
}
