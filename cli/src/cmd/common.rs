//! Options shared by the commands that build an environment.

use anyhow::{bail, Context, Result};
use auv_bridge::SimConfig;
use auv_plugins::cpm::DistanceMode;
use auv_plugins::observation::ObsConfig;
use auv_plugins::scene::Scene;
use auv_plugins::sonar::SonarConfig;
use auv_schemas::ObsMode;
use clap::{Args, ValueEnum};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum ObsArg {
    Paper,
    Rich,
}

impl From<ObsArg> for ObsMode {
    fn from(o: ObsArg) -> Self {
        match o {
            ObsArg::Paper => ObsMode::Paper,
            ObsArg::Rich => ObsMode::Rich,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum DistanceArg {
    Surface,
    Centre,
}

impl From<DistanceArg> for DistanceMode {
    fn from(d: DistanceArg) -> Self {
        match d {
            DistanceArg::Surface => DistanceMode::Surface,
            DistanceArg::Centre => DistanceMode::Centre,
        }
    }
}

/// The world an episode runs in.
#[derive(Args, Clone, Debug)]
pub struct WorldArgs {
    /// Built-in scene name (basic, multi-dynamic, random, dense, corridor) or a scene file path.
    #[arg(long, default_value = "multi-dynamic")]
    pub scene: String,
    /// Start shuttles at their first end point (the paper's literal scene) instead of a seeded phase.
    #[arg(long)]
    pub fixed_phase: bool,
    /// Observation mode.
    #[arg(long, value_enum, default_value = "paper")]
    pub obs: ObsArg,
    /// Mask moves that leave the box or that the action-conditioned CPM rates D.
    #[arg(long)]
    pub shield: bool,
    /// CPM distance: surface (sphere to box) or the paper's centre-to-centre.
    #[arg(long, value_enum, default_value = "surface")]
    pub distance: DistanceArg,
    /// Sonar: realistic preset (noise 0.1 m, detection 0.95, occlusion).
    #[arg(long)]
    pub realistic_sonar: bool,
    /// Sonar range, metres.
    #[arg(long)]
    pub sonar_range: Option<f64>,
    /// Sonar position noise (std, metres).
    #[arg(long)]
    pub sonar_noise: Option<f64>,
    /// Sonar detection probability.
    #[arg(long)]
    pub sonar_pd: Option<f64>,
    /// Reward without the CPM term (R = R1 + R3), as the paper's lstm-ppo.
    #[arg(long)]
    pub no_cpm_reward: bool,
}

impl WorldArgs {
    pub fn scene(&self) -> Result<Scene> {
        let mut scene = Scene::load(&self.scene)?;
        scene.fixed_phase |= self.fixed_phase;
        Ok(scene)
    }

    pub fn config(&self) -> Result<SimConfig> {
        let mut c = SimConfig::new(self.scene()?);
        c.obs = ObsConfig {
            mode: self.obs.into(),
            shield: self.shield,
            ..ObsConfig::default()
        };
        c.cpm.distance = self.distance.into();
        if self.realistic_sonar {
            c.sonar = SonarConfig::realistic();
        }
        if let Some(r) = self.sonar_range {
            c.sonar.range = r;
        }
        if let Some(n) = self.sonar_noise {
            c.sonar.noise_std = n;
        }
        if let Some(p) = self.sonar_pd {
            c.sonar.detection_probability = p;
        }
        c.reward.use_cpm = !self.no_cpm_reward;
        if let Err(e) = c.validate() {
            bail!("invalid configuration: {e}");
        }
        Ok(c)
    }
}

/// Prints a value as one line of JSON on stdout.
pub fn print_json(v: &impl serde::Serialize) -> Result<()> {
    println!(
        "{}",
        serde_json::to_string(v).context("serialising output")?
    );
    Ok(())
}
