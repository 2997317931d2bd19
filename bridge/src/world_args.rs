//! The world flags every command shares (`--scene`, `--obs`, `--shield`, the sonar, the CPM,
//! the reward) and the peer layout flag: what both the bus commands and `bench` parse.

use crate::peer::Layout;
use crate::sim::SimConfig;
use anyhow::{bail, Result};
use auv_plugins::cpm::DistanceMode;
use auv_plugins::observation::{ObsConfig, ShieldFallback};
use auv_plugins::scene::Scene;
use auv_plugins::sonar::{SonarConfig, SonarParam};
use auv_schemas::ObsMode;
use clap::{Args, ValueEnum};

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum ObsArg {
    Paper,
    Rich,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum FallbackArg {
    Inside,
    Best,
}

impl FallbackArg {
    pub fn fallback(self) -> ShieldFallback {
        match self {
            FallbackArg::Inside => ShieldFallback::Inside,
            FallbackArg::Best => ShieldFallback::Best,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum DistanceArg {
    Surface,
    Centre,
}

/// The world of an episode: the same flags as `auv run`, so a master can hand them to the
/// peers it spawns and every process builds the same [`SimConfig`].
#[derive(Args, Clone, Debug)]
pub struct PeerWorld {
    /// Built-in scene name (basic, multi-dynamic, random, dense, corridor) or a scene file path
    /// [default: multi-dynamic; with --checkpoint, the scene it was trained on].
    #[arg(long)]
    pub scene: Option<String>,
    /// Start shuttles at their first end point instead of a seeded phase.
    #[arg(long)]
    pub fixed_phase: bool,
    /// The observation: paper (the paper's 10 + 3k values) or rich [default: paper].
    #[arg(long, value_enum)]
    pub obs: Option<ObsArg>,
    /// Mask moves that leave the box or that the action-conditioned CPM rates D.
    #[arg(long)]
    pub shield: bool,
    /// With --shield, or over a checkpoint's own shield: mask at worst G <= this fraction of
    /// G_max instead of at rating D (0.2): in [-1, 1], or down to -2 with `--cpm-guard
    /// STEPS,MARGIN,below` (contact only).
    #[arg(long, allow_negative_numbers = true)]
    pub shield_g: Option<f64>,
    /// With --shield: what it allows when no move clears the threshold: every move that stays
    /// in the box (inside), or only those with the highest G among them (best) [default:
    /// inside; with --checkpoint, its own].
    #[arg(long, value_enum)]
    pub shield_fallback: Option<FallbackArg>,
    /// The CPM's distance: to the obstacle's surface or to its centre [default: surface].
    #[arg(long, value_enum)]
    pub distance: Option<DistanceArg>,
    /// The realistic sonar: position noise 0.1 m, detection probability 0.95, occlusion. The
    /// flags below change one of its parameters (or the ideal sonar's without this flag).
    #[arg(long)]
    pub realistic_sonar: bool,
    /// Maximum range to the obstacle surface, metres (15).
    #[arg(long)]
    pub sonar_range: Option<f64>,
    /// Standard deviation of the Gaussian noise on each measured centre coordinate, metres.
    #[arg(long)]
    pub sonar_noise: Option<f64>,
    /// Probability that an obstacle in view is reported, in [0, 1].
    #[arg(long)]
    pub sonar_pd: Option<f64>,
    /// Hide obstacles behind another obstacle (true or false).
    #[arg(long, value_name = "BOOL")]
    pub sonar_occlusion: Option<bool>,
    /// With occlusion: whether a box overlapping an obstacle can hide it (true, the default
    /// and the realistic sonar's: two overlapping obstacles then hide each other however
    /// near) or only boxes apart from it can (false).
    #[arg(long, value_name = "BOOL")]
    pub sonar_overlaps_occlude: Option<bool>,
    #[arg(long)]
    pub no_cpm_reward: bool,
    /// R2 per rating A, B, C, D instead of the paper's 0.2,0.1,-10,-30.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub r2_ratings: Option<Vec<f64>>,
    /// Compute the action-conditioned CPM (what `cpm-greedy` reads).
    #[arg(long)]
    pub action_conditioned: bool,
    /// The CPM's velocity estimate: paper (two consecutive centres), filtered (alpha-beta,
    /// for noisy sonars) or alpha-beta:ALPHA,BETA,GATE,COAST[,walls]. With `walls` a track's
    /// prediction comes back off the world box's walls, as the scenes' bounce obstacles do.
    #[arg(long, value_parser = auv_plugins::cpm::Tracker::parse)]
    pub cpm_tracker: Option<auv_plugins::cpm::Tracker>,
    /// With a filtering --cpm-tracker: obstacles the sonar missed this frame, carried on the
    /// tracker's prediction, still count in the action-conditioned CPM (the shield, cpm-greedy,
    /// the rich observation's per-action G).
    #[arg(long)]
    pub cpm_coasting: bool,
    /// STEPS,MARGIN[,below][,escape]: a move that brings the vehicle within MARGIN metres of an
    /// obstacle in its first STEPS steps gets the lowest G (the shield masks it, cpm-greedy
    /// ranks it last). With `below` that G is -2 G_max, under G's own floor, so that
    /// --shield-g below -1 masks contact and nothing else. With `escape` (STEPS at most 20)
    /// such moves are searched for a sequence of moves that stays clear for STEPS steps: the
    /// ones with a way out, and the most room, rank above those without.
    #[arg(long, value_name = "STEPS,MARGIN[,below][,escape]", value_parser = auv_plugins::cpm::Guard::parse)]
    pub cpm_guard: Option<auv_plugins::cpm::Guard>,
}

/// The scene of `--scene` when none is given (and no checkpoint names one).
pub const DEFAULT_SCENE: &str = "multi-dynamic";

impl PeerWorld {
    /// `--scene`, or `default` when it was not given.
    pub fn scene_or<'a>(&'a self, default: &'a str) -> &'a str {
        self.scene.as_deref().unwrap_or(default)
    }

    pub fn config(&self) -> Result<SimConfig> {
        let mut scene = Scene::load(self.scene_or(DEFAULT_SCENE))?;
        scene.fixed_phase |= self.fixed_phase;
        let mut c = SimConfig::new(scene);
        let mode = match self.obs.unwrap_or(ObsArg::Paper) {
            ObsArg::Paper => ObsMode::Paper,
            ObsArg::Rich => ObsMode::Rich,
        };
        c.obs = ObsConfig {
            mode,
            shield: self.shield,
            shield_g: self.shield_g,
            shield_fallback: self
                .shield_fallback
                .map_or_else(ShieldFallback::default, FallbackArg::fallback),
            ..ObsConfig::default()
        };
        c.cpm.distance = match self.distance.unwrap_or(DistanceArg::Surface) {
            DistanceArg::Surface => DistanceMode::Surface,
            DistanceArg::Centre => DistanceMode::Centre,
        };
        c.cpm.action_conditioned |= self.action_conditioned;
        if let Some(t) = self.cpm_tracker {
            c.cpm.tracker = t;
        }
        c.cpm.coasting_in_action_g |= self.cpm_coasting;
        if let Some(g) = self.cpm_guard {
            c.cpm.guard = Some(g);
        }
        self.apply_sonar(&mut c.sonar);
        c.reward.use_cpm = !self.no_cpm_reward;
        if let Some(r) = &self.r2_ratings {
            c.reward.rating = r
                .as_slice()
                .try_into()
                .map_err(|_| anyhow::anyhow!("--r2-ratings takes 4 values, got {}", r.len()))?;
        }
        if let Err(e) = c.validate() {
            bail!("invalid configuration: {e}");
        }
        Ok(c)
    }

    /// A checkpoint brings its own observation, shield and reward: the flags that would change
    /// them are refused rather than silently ignored.
    pub fn reject_for_checkpoint(&self) -> Result<()> {
        let given = [
            (self.shield, "--shield"),
            (self.no_cpm_reward, "--no-cpm-reward"),
            (self.r2_ratings.is_some(), "--r2-ratings"),
            (self.action_conditioned, "--action-conditioned"),
        ];
        let flags: Vec<&str> = given.iter().filter(|g| g.0).map(|g| g.1).collect();
        if !flags.is_empty() {
            bail!(
                "{} cannot be combined with --checkpoint: the checkpoint sets its own observation, \
                 shield and reward (the sonar flags, --cpm-tracker, --cpm-coasting, --cpm-guard, \
                 --shield-g and --shield-fallback do apply to it)",
                flags.join(", ")
            );
        }
        Ok(())
    }

    /// The conditions a checkpoint runs under, over its own world `sim`: the sonar flags, the
    /// CPM's tracker, coasting and guard, and the shield's threshold and fallback. Each flag
    /// given replaces the checkpoint's setting; the others keep it.
    pub fn apply_conditions(&self, sim: &mut SimConfig) -> Result<()> {
        self.apply_sonar(&mut sim.sonar);
        if let Some(t) = self.cpm_tracker {
            sim.cpm.tracker = t;
        }
        sim.cpm.coasting_in_action_g |= self.cpm_coasting;
        if let Some(g) = self.cpm_guard {
            sim.cpm.guard = Some(g);
        }
        if let Some(f) = self.shield_fallback {
            if !sim.obs.shield {
                bail!("--shield-fallback: the checkpoint has no shield to fall back from");
            }
            sim.obs.shield_fallback = f.fallback();
        }
        if let Some(g) = self.shield_g {
            if !sim.obs.shield {
                bail!("--shield-g: the checkpoint has no shield to set the threshold of");
            }
            sim.obs.shield_g = Some(g);
        }
        if let Err(e) = sim.validate() {
            bail!("invalid configuration: {e}");
        }
        Ok(())
    }

    /// Whether any flag of the world is given: without one, a peer that joins a master (an
    /// external agent) takes the master's world instead of checking its own against it.
    pub fn given(&self) -> bool {
        let PeerWorld {
            scene,
            fixed_phase,
            obs,
            shield,
            shield_g,
            shield_fallback,
            distance,
            realistic_sonar: _,
            sonar_range: _,
            sonar_noise: _,
            sonar_pd: _,
            sonar_occlusion: _,
            sonar_overlaps_occlude: _,
            no_cpm_reward,
            r2_ratings,
            action_conditioned,
            cpm_tracker,
            cpm_coasting,
            cpm_guard,
        } = self;
        scene.is_some()
            || *fixed_phase
            || obs.is_some()
            || *shield
            || shield_g.is_some()
            || shield_fallback.is_some()
            || distance.is_some()
            || self.sets_sonar()
            || *no_cpm_reward
            || r2_ratings.is_some()
            || *action_conditioned
            || cpm_tracker.is_some()
            || *cpm_coasting
            || cpm_guard.is_some()
    }

    /// Whether any sonar flag is given.
    pub fn sets_sonar(&self) -> bool {
        self.realistic_sonar
            || self.sonar_range.is_some()
            || self.sonar_noise.is_some()
            || self.sonar_pd.is_some()
            || self.sonar_occlusion.is_some()
            || self.sonar_overlaps_occlude.is_some()
    }

    /// The sonar flags over `sonar`: `--realistic-sonar` replaces it with the realistic sonar,
    /// then each parameter flag sets its parameter, fixed in every episode even where `sonar`
    /// randomises it. Checked by `SonarConfig::validate`.
    pub fn apply_sonar(&self, sonar: &mut SonarConfig) {
        if self.realistic_sonar {
            *sonar = SonarConfig::realistic();
        }
        if let Some(r) = self.sonar_range {
            sonar.range = r;
        }
        if let Some(n) = self.sonar_noise {
            sonar.noise_std = n;
            sonar.fix(SonarParam::NoiseStd);
        }
        if let Some(p) = self.sonar_pd {
            sonar.detection_probability = p;
            sonar.fix(SonarParam::DetectionProbability);
        }
        if let Some(o) = self.sonar_occlusion {
            sonar.occlusion = o;
        }
        if let Some(o) = self.sonar_overlaps_occlude {
            sonar.overlaps_occlude = o;
        }
    }

    /// The flags that reproduce this world in another process.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = vec![
            "--scene".to_string(),
            self.scene_or(DEFAULT_SCENE).to_string(),
        ];
        let flag = |a: &mut Vec<String>, on: bool, f: &str| {
            if on {
                a.push(f.into())
            }
        };
        flag(&mut a, self.fixed_phase, "--fixed-phase");
        a.extend([
            "--obs".into(),
            if self.obs == Some(ObsArg::Rich) {
                "rich"
            } else {
                "paper"
            }
            .into(),
        ]);
        flag(&mut a, self.shield, "--shield");
        if let Some(f) = self.shield_fallback {
            let name = match f {
                FallbackArg::Inside => "inside",
                FallbackArg::Best => "best",
            };
            a.extend(["--shield-fallback".into(), name.into()]);
        }
        a.extend([
            "--distance".into(),
            if self.distance == Some(DistanceArg::Centre) {
                "centre"
            } else {
                "surface"
            }
            .into(),
        ]);
        flag(&mut a, self.realistic_sonar, "--realistic-sonar");
        if let Some(t) = self.cpm_tracker {
            a.extend(["--cpm-tracker".into(), t.spec()]);
        }
        for (f, v) in [
            ("--sonar-range", self.sonar_range),
            ("--sonar-noise", self.sonar_noise),
            ("--sonar-pd", self.sonar_pd),
            ("--shield-g", self.shield_g),
        ] {
            if let Some(v) = v {
                // `{:?}` prints the shortest string that parses back to the same f64.
                a.extend([f.into(), format!("{v:?}")]);
            }
        }
        if let Some(o) = self.sonar_occlusion {
            a.extend(["--sonar-occlusion".into(), o.to_string()]);
        }
        if let Some(o) = self.sonar_overlaps_occlude {
            a.extend(["--sonar-overlaps-occlude".into(), o.to_string()]);
        }
        flag(&mut a, self.no_cpm_reward, "--no-cpm-reward");
        if let Some(r) = &self.r2_ratings {
            let values: Vec<String> = r.iter().map(|v| format!("{v:?}")).collect();
            a.extend(["--r2-ratings".into(), values.join(",")]);
        }
        flag(&mut a, self.action_conditioned, "--action-conditioned");
        flag(&mut a, self.cpm_coasting, "--cpm-coasting");
        if let Some(g) = self.cpm_guard {
            a.extend(["--cpm-guard".into(), g.spec()]);
        }
        a
    }
}

/// Which bus, and how to reach it.
/// `per-plugin`, `sim-group`, or an explicit layout ([`Layout`]); checked against the world's
/// graph when the peers start.
pub fn parse_peers(s: &str) -> Result<Layout, String> {
    s.parse()
        .map_err(|e: crate::peer::LayoutError| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_plugins::sonar::SonarRanges;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        world: PeerWorld,
    }

    /// A parameter flag fixes that parameter in every episode of a randomised sonar and leaves
    /// the other randomised; `--realistic-sonar` replaces the whole sonar.
    #[test]
    fn sonar_flags_fix_what_a_randomised_sonar_would_draw() {
        let randomised = SonarConfig {
            randomise: Some(SonarRanges {
                noise_std: Some([0.0, 0.2]),
                detection_probability: Some([0.85, 1.0]),
            }),
            ..SonarConfig::realistic()
        };
        let with = |args: &[&str]| {
            let mut s = randomised;
            let argv = std::iter::once("t").chain(args.iter().copied());
            Cli::parse_from(argv).world.apply_sonar(&mut s);
            s
        };
        assert_eq!(with(&[]), randomised);
        let noise = with(&["--sonar-noise", "0.3"]);
        assert_eq!(noise.of_episode(5).noise_std, 0.3);
        assert_eq!(
            noise.randomise,
            Some(SonarRanges {
                noise_std: None,
                detection_probability: Some([0.85, 1.0]),
            })
        );
        let both = with(&["--sonar-noise", "0.3", "--sonar-pd", "0.8"]);
        assert_eq!(both.randomise, None);
        assert_eq!(both.of_episode(5).detection_probability, 0.8);
        assert_eq!(with(&["--realistic-sonar"]), SonarConfig::realistic());
        let apart = with(&["--realistic-sonar", "--sonar-overlaps-occlude", "false"]);
        assert!(apart.occlusion && !apart.overlaps_occlude);
    }

    #[test]
    fn overlaps_occlude_reaches_the_peers() {
        let world =
            |args: &[&str]| Cli::parse_from(std::iter::once("t").chain(args.iter().copied())).world;
        let w = world(&["--realistic-sonar", "--sonar-overlaps-occlude", "false"]);
        let again = world(&w.to_args().iter().map(String::as_str).collect::<Vec<_>>());
        assert!(!again.config().unwrap().sonar.overlaps_occlude);
        assert_eq!(again.config().unwrap().sonar, w.config().unwrap().sonar);
    }

    /// `--cpm-coasting` reaches the world and the peers' flags, and without a filtering
    /// tracker it is a clear error.
    #[test]
    fn cpm_coasting_needs_a_filtering_tracker_and_reaches_the_peers() {
        let world =
            |args: &[&str]| Cli::parse_from(std::iter::once("t").chain(args.iter().copied())).world;
        let w = world(&[
            "--scene",
            "dense",
            "--cpm-tracker",
            "filtered",
            "--cpm-coasting",
        ]);
        assert!(w.config().unwrap().cpm.coasting_in_action_g);
        let again = world(&w.to_args().iter().map(String::as_str).collect::<Vec<_>>());
        assert_eq!(again.config().unwrap().cpm, w.config().unwrap().cpm);
        assert!(
            !world(&["--scene", "dense"])
                .config()
                .unwrap()
                .cpm
                .coasting_in_action_g
        );
        let err = world(&["--scene", "dense", "--cpm-coasting"])
            .config()
            .unwrap_err();
        assert!(err.to_string().contains("filtering tracker"), "{err}");
    }

    /// `--cpm-guard` and `--shield-fallback` reach the world and the peers' flags; without
    /// them the flags and the world are as before.
    #[test]
    fn the_guard_and_the_fallback_reach_the_world_and_the_peers() {
        use auv_plugins::cpm::Guard;
        let world =
            |args: &[&str]| Cli::parse_from(std::iter::once("t").chain(args.iter().copied())).world;
        let w = world(&[
            "--scene",
            "dense",
            "--shield",
            "--cpm-guard",
            "8,0.2",
            "--shield-fallback",
            "best",
        ]);
        let c = w.config().unwrap();
        assert_eq!(c.cpm.guard, Some(Guard::new(8, 0.2)));
        assert_eq!(c.obs.shield_fallback, ShieldFallback::Best);
        let again = world(&w.to_args().iter().map(String::as_str).collect::<Vec<_>>());
        let c2 = again.config().unwrap();
        assert_eq!((c2.cpm, c2.obs), (c.cpm, c.obs));
        let plain = world(&["--scene", "dense", "--shield"]);
        let args = plain.to_args();
        assert!(!args
            .iter()
            .any(|a| a.contains("guard") || a.contains("fallback")));
        let p = plain.config().unwrap();
        assert_eq!(
            (p.cpm.guard, p.obs.shield_fallback),
            (None, ShieldFallback::Inside)
        );
        let bad = Cli::try_parse_from(["t", "--cpm-guard", "0,0.2"]);
        assert!(bad.err().unwrap().to_string().contains("steps"));
        // Contact only: a shield below -1 needs the guard's mark below G's floor.
        let shield = [
            "--scene",
            "random",
            "--shield",
            "--shield-g",
            "-1.5",
            "--cpm-guard",
        ];
        let at_floor = world(&[&shield[..], &["8,0.2"]].concat());
        let e = at_floor.config().unwrap_err().to_string();
        assert!(e.contains("below_floor"), "{e}");
        let below = world(&[&shield[..], &["8,0.2,below"]].concat())
            .config()
            .unwrap();
        assert!(below.cpm.guard.unwrap().below_floor);
        assert_eq!(below.obs.shield_g, Some(-1.5));
    }

    /// Over a checkpoint's own world, each condition flag given replaces its setting, in
    /// either direction (`inside` undoes a checkpoint's `best`); a fallback without a shield
    /// and a flag the checkpoint fixes are errors.
    #[test]
    fn conditions_replace_a_checkpoints_settings_and_refuse_what_it_fixes() {
        use auv_plugins::cpm::Guard;
        let world =
            |args: &[&str]| Cli::parse_from(std::iter::once("t").chain(args.iter().copied())).world;
        let mut trained = world(&[
            "--scene",
            "dense",
            "--shield",
            "--shield-fallback",
            "best",
            "--cpm-guard",
            "8,0.2",
        ])
        .config()
        .unwrap();
        trained.sonar.randomise = Some(auv_plugins::sonar::SonarRanges {
            noise_std: Some([0.0, 0.2]),
            detection_probability: None,
        });
        let under = |args: &[&str]| {
            let mut c = trained.clone();
            world(args).apply_conditions(&mut c).map(|()| c)
        };
        assert_eq!(under(&[]).unwrap(), trained);
        let inside = under(&["--shield-fallback", "inside"]).unwrap();
        assert_eq!(inside.obs.shield_fallback, ShieldFallback::Inside);
        let guard = under(&["--cpm-guard", "4,0.1"]).unwrap().cpm.guard;
        assert_eq!(guard, Some(Guard::new(4, 0.1)));
        assert_eq!(
            under(&["--sonar-noise", "0.3"]).unwrap().sonar.randomise,
            None
        );

        let mut unshielded = trained.clone();
        unshielded.obs.shield = false;
        let err = world(&["--shield-fallback", "best"])
            .apply_conditions(&mut unshielded)
            .unwrap_err();
        assert!(err.to_string().contains("no shield"), "{err}");
        let err = under(&["--sonar-pd", "1.5"]).unwrap_err();
        assert!(err.to_string().contains("detection probability"), "{err}");
        // A stricter (or looser) shield over the checkpoint's own, within the shield's range.
        let strict = under(&["--shield-g", "-0.3"]).unwrap();
        assert_eq!(strict.obs.shield_g, Some(-0.3));
        assert!(under(&["--shield-g", "-1.5"]).is_err());
        let err = world(&["--shield-g", "-0.3"])
            .apply_conditions(&mut unshielded.clone())
            .unwrap_err();
        assert!(err.to_string().contains("no shield"), "{err}");

        assert!(world(&["--cpm-guard", "4,0.1"])
            .reject_for_checkpoint()
            .is_ok());
        let err = world(&["--shield", "--r2-ratings", "0,0,-1,-2"])
            .reject_for_checkpoint()
            .unwrap_err();
        assert!(
            err.to_string().contains("--shield, --r2-ratings cannot"),
            "{err}"
        );
    }
}
