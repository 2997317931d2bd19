//! The collision prediction model (SPEC §5, eq 8-16).
//!
//! For each detected obstacle the CPM estimates a velocity from two consecutive sonar centres
//! (or, beyond the paper, with an alpha-beta filter per track: [`Tracker`]), rolls the AUV (repeating an action) and the obstacle (keeping its velocity) forward `m` steps,
//! scores each predicted distance, and sums the scores with discount `gamma` into `G`. `G` is
//! rated A (safe) to D (collision predicted), with thresholds kept as fractions of the maximum.

use crate::geometry::{metres_from_lattice, point_box_distance_sq, v3, Aabb, LATTICE_M, V3};
use crate::tracker::{AlphaBetaParams, AlphaBetaTracker};
use auv_schemas::{
    Action, CpmRatings, Pose, Rating, SonarFrame, Stamp, TrackRating, Tracks, NUM_ACTIONS,
};
use serde::{Deserialize, Serialize};

/// How the predicted distance between AUV and obstacle is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistanceMode {
    /// AUV sphere surface to obstacle box (parry3d): meaningful for long bars and walls.
    Surface,
    /// The paper's centre-to-centre distance (eq 11), only meaningful for small cubes.
    Centre,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CpmParams {
    /// Prediction horizon in steps.
    pub m: u32,
    pub gamma: f64,
    /// Distance levels of eq 12, metres, descending: R = 2 above [0], 1 above [1], -1 above [2], else -2.
    pub levels: [f64; 3],
    /// Scores of eq 12 for the four distance bands, from far to near.
    pub scores: [f64; 4],
    /// Rating thresholds of eq 15 as fractions of the maximum G: A above [0], B above [1], C above [2].
    pub fractions: [f64; 3],
    pub distance: DistanceMode,
    pub auv_radius: f64,
    /// Also compute the action-conditioned CPM (worst G per action). The environment turns it
    /// on whenever the observation, the shield or a planner reads it.
    pub action_conditioned: bool,
    /// How a track's velocity is estimated.
    #[serde(skip_serializing_if = "Tracker::is_paper")]
    pub tracker: Tracker,
    /// Let the tracks a filtering tracker coasts (missed or occluded in this frame, carried on
    /// its prediction) into the action-conditioned G, so that the shield, the planners and the
    /// rich observation's per-action G still see an obstacle the sonar lost. The ratings (R2,
    /// the observation's obstacle slots) stay on the tracks seen in the frame. Off: a missed
    /// obstacle is clear water to the shield until it is seen again.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub coasting_in_action_g: bool,
    /// Contact within the first few steps of a move's roll-out gives that move the lowest G
    /// there is, so the shield masks it and every planner ranks it last. G alone sums a
    /// 30-step horizon, so a cube that will touch the vehicle in two steps and then pass by
    /// can leave a move well above any threshold. The ratings and R2 stay G's own.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub guard: Option<Guard>,
}

/// The contact guard of the action-conditioned CPM: a move is guarded when, repeated for up to
/// `steps` steps, it brings the vehicle's sphere within `margin` metres of an obstacle's
/// predicted box (a seen track, or a coasting one with `coasting_in_action_g`).
///
/// A guarded move gets G's floor, −G_max, or with `below_floor` −2 G_max. G itself reaches
/// its floor whenever every step of the roll-out lies within the last distance level (2 m), as
/// when the vehicle skirts a large obstacle; a shield at `shield_g = -1` masks those moves too.
/// Below the floor, a shield at `shield_g < -1` masks the guarded moves and no others.
///
/// With `escape`, a guarded move is also searched for a way out: whether some sequence of
/// moves after it (not only the move repeated) keeps the vehicle clear for `steps` steps,
/// inside the world box. A move with a way out ranks within `G_max / steps` below the guard's
/// G, by the room its best sequence keeps; one without is *trapped* and ranks below those, the
/// lower the sooner it makes contact. So the shield's `best` fallback and cpm-greedy take the
/// guarded move that gets away best.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "GuardFields")]
pub struct Guard {
    pub steps: u32,
    pub margin: f64,
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub below_floor: bool,
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub escape: bool,
}

/// The longest guard an escape search takes: the search visits up to about `steps^4` nodes.
pub const ESCAPE_MAX_STEPS: u32 = 20;

/// [`Guard`] as written, checked on the way in.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GuardFields {
    steps: u32,
    margin: f64,
    #[serde(default)]
    below_floor: bool,
    #[serde(default)]
    escape: bool,
}

impl TryFrom<GuardFields> for Guard {
    type Error = String;
    fn try_from(f: GuardFields) -> Result<Self, String> {
        let g = Guard {
            steps: f.steps,
            margin: f.margin,
            below_floor: f.below_floor,
            escape: f.escape,
        };
        g.validate()?;
        Ok(g)
    }
}

impl Guard {
    /// A guard of `steps` steps at `margin` metres that marks contact at G's floor.
    pub fn new(steps: u32, margin: f64) -> Guard {
        Guard {
            steps,
            margin,
            below_floor: false,
            escape: false,
        }
    }

    /// `STEPS,MARGIN` then any of `below` and `escape`, e.g. `8,0.2` or `8,0.2,escape`.
    pub fn parse(s: &str) -> Result<Guard, String> {
        let bad = || {
            format!(
                "guard `{s}`: expected STEPS,MARGIN, then optionally `below` and/or `escape` \
                 (e.g. 8,0.2 or 8,0.2,escape)"
            )
        };
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        let [k, m, flags @ ..] = &parts[..] else {
            return Err(bad());
        };
        let mut g = Guard::new(k.parse().map_err(|_| bad())?, m.parse().map_err(|_| bad())?);
        for f in flags {
            let flag = match *f {
                "below" => &mut g.below_floor,
                "escape" => &mut g.escape,
                _ => return Err(bad()),
            };
            if std::mem::replace(flag, true) {
                return Err(bad());
            }
        }
        g.validate()?;
        Ok(g)
    }

    /// The inverse of [`Guard::parse`].
    pub fn spec(&self) -> String {
        let below = if self.below_floor { ",below" } else { "" };
        let escape = if self.escape { ",escape" } else { "" };
        format!("{},{:?}{below}{escape}", self.steps, self.margin)
    }

    /// The G a guarded move gets, for a CPM of maximum `g_max`.
    pub fn contact_g(&self, g_max: f64) -> f64 {
        if self.below_floor {
            -2.0 * g_max
        } else {
            -g_max
        }
    }

    fn validate(&self) -> Result<(), String> {
        if !(1..=1000).contains(&self.steps) {
            return Err(format!("guard steps = {} must be in 1..=1000", self.steps));
        }
        if self.escape && self.steps > ESCAPE_MAX_STEPS {
            return Err(format!(
                "guard steps = {} with escape must be at most {ESCAPE_MAX_STEPS}",
                self.steps
            ));
        }
        if !(self.margin.is_finite() && self.margin >= 0.0) {
            return Err(format!(
                "guard margin = {} must be a distance >= 0 (metres)",
                self.margin
            ));
        }
        Ok(())
    }
}

/// The velocity estimate of a track.
///
/// The paper differences two consecutive centres. Under a noisy sonar (σ = 0.1 m per
/// coordinate) that velocity has a noise of 0.14 m/step per axis, as much as the obstacles'
/// speeds, and a 30-step roll-out turns it into metres. The alpha-beta filter smooths it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Tracker {
    /// SPEC §5: the difference of the last two centres; a track lives one frame.
    #[default]
    TwoFrame,
    /// Per track, `x += v dt + alpha r`, `v += beta r / dt`, with `r` the residual of the new
    /// centre against the prediction. A residual beyond `gate` metres (a bounce, or a track
    /// re-acquired far off) restarts the track from its last two centres. A track unseen for
    /// up to `coast` frames (a missed detection, an occlusion) keeps its state. With
    /// `walls`, a prediction that would carry a track's box through a wall of the world comes
    /// back off it, as the scenes' `bounce` obstacles do.
    AlphaBeta {
        alpha: f64,
        beta: f64,
        gate: f64,
        coast: u32,
        walls: bool,
    },
}

impl TryFrom<String> for Tracker {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        Tracker::parse(&s)
    }
}

impl From<Tracker> for String {
    fn from(t: Tracker) -> String {
        t.spec()
    }
}

impl Tracker {
    /// The filter tuned for `SonarConfig::realistic()` (see docs/RESULTS.md).
    pub const FILTERED: Tracker = Tracker::AlphaBeta {
        alpha: 0.4,
        beta: 0.1,
        gate: 0.8,
        coast: 5,
        walls: false,
    };

    pub fn is_paper(&self) -> bool {
        *self == Tracker::TwoFrame
    }

    /// `paper`, `filtered` ([`Tracker::FILTERED`]) or `alpha-beta:ALPHA,BETA,GATE,COAST`, with
    /// `,walls` after it for tracks that come back off the world's walls.
    pub fn parse(s: &str) -> Result<Tracker, String> {
        let t = match s {
            "paper" => Tracker::TwoFrame,
            "filtered" => Tracker::FILTERED,
            _ => {
                let bad = || {
                    format!(
                        "tracker `{s}`: expected paper, filtered or \
                         alpha-beta:ALPHA,BETA,GATE,COAST[,walls]"
                    )
                };
                let args = s.strip_prefix("alpha-beta:").ok_or_else(bad)?;
                let v: Vec<&str> = args.split(',').map(str::trim).collect();
                let (a, b, g, c, walls) = match v.as_slice() {
                    [a, b, g, c] => (a, b, g, c, false),
                    [a, b, g, c, "walls"] => (a, b, g, c, true),
                    _ => return Err(bad()),
                };
                let f = |x: &str| x.parse::<f64>().map_err(|_| bad());
                Tracker::AlphaBeta {
                    alpha: f(a)?,
                    beta: f(b)?,
                    gate: f(g)?,
                    coast: c.parse().map_err(|_| bad())?,
                    walls,
                }
            }
        };
        t.validate()?;
        Ok(t)
    }

    /// The inverse of [`Tracker::parse`].
    pub fn spec(&self) -> String {
        match *self {
            Tracker::TwoFrame => "paper".into(),
            t if t == Tracker::FILTERED => "filtered".into(),
            Tracker::AlphaBeta {
                alpha,
                beta,
                gate,
                coast,
                walls,
            } => {
                let walls = if walls { ",walls" } else { "" };
                format!("alpha-beta:{alpha:?},{beta:?},{gate:?},{coast}{walls}")
            }
        }
    }

    fn validate(&self) -> Result<(), String> {
        match *self {
            Tracker::TwoFrame => Ok(()),
            Tracker::AlphaBeta {
                alpha,
                beta,
                gate,
                coast,
                ..
            } => {
                if !(0.0..=1.0).contains(&alpha) || !(0.0..=1.0).contains(&beta) {
                    return Err(format!(
                        "tracker alpha = {alpha} and beta = {beta} must lie in [0, 1]"
                    ));
                }
                if !(gate.is_finite() && gate > 0.0) {
                    return Err(format!("tracker gate = {gate} must be a positive distance"));
                }
                if coast > 1000 {
                    return Err(format!(
                        "tracker coast = {coast} frames must be at most 1000"
                    ));
                }
                Ok(())
            }
        }
    }
}

impl Default for CpmParams {
    fn default() -> Self {
        Self {
            m: 30,
            gamma: 0.95,
            levels: [5.0, 3.5, 2.0],
            scores: [2.0, 1.0, -1.0, -2.0],
            fractions: [0.8, 0.6, 0.2],
            distance: DistanceMode::Surface,
            auv_radius: 0.5,
            action_conditioned: false,
            tracker: Tracker::TwoFrame,
            coasting_in_action_g: false,
            guard: None,
        }
    }
}

impl CpmParams {
    pub fn validate(&self) -> Result<(), String> {
        if self.m == 0 || self.m > 10_000 {
            return Err(format!("m = {} must be in 1..=10000", self.m));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(format!("gamma = {} must be in (0, 1]", self.gamma));
        }
        if !(self.levels[0] >= self.levels[1] && self.levels[1] >= self.levels[2]) {
            return Err(format!("levels {:?} must be descending", self.levels));
        }
        if !(self.auv_radius.is_finite() && self.auv_radius >= 0.0) {
            return Err(format!("auv_radius {} must be >= 0", self.auv_radius));
        }
        if self
            .scores
            .iter()
            .chain(&self.levels)
            .chain(&self.fractions)
            .any(|x| !x.is_finite())
        {
            return Err("levels, scores and fractions must be finite".into());
        }
        if self.coasting_in_action_g && self.tracker.is_paper() {
            return Err(
                "coasting_in_action_g (--cpm-coasting) needs a filtering tracker \
                 (tracker = \"filtered\", --cpm-tracker filtered): the paper's two-frame \
                 estimate keeps no track past its frame"
                    .into(),
            );
        }
        if let Some(g) = &self.guard {
            g.validate()?;
        }
        self.tracker.validate()
    }

    /// eq 12.
    pub fn score(&self, d: f64) -> f64 {
        if d > self.levels[0] {
            self.scores[0]
        } else if d > self.levels[1] {
            self.scores[1]
        } else if d > self.levels[2] {
            self.scores[2]
        } else {
            self.scores[3]
        }
    }

    /// The largest possible G: every step scored at the far level.
    pub fn g_max(&self) -> f64 {
        self.scores[0] * discount_sum(self.gamma, self.m)
    }

    /// eq 15.
    pub fn rating(&self, g: f64) -> Rating {
        let max = self.g_max();
        if g > self.fractions[0] * max {
            Rating::A
        } else if g > self.fractions[1] * max {
            Rating::B
        } else if g > self.fractions[2] * max {
            Rating::C
        } else {
            Rating::D
        }
    }
}

fn discount_sum(gamma: f64, m: u32) -> f64 {
    if gamma == 1.0 {
        m as f64
    } else {
        (1.0 - gamma.powi(m as i32)) / (1.0 - gamma)
    }
}

/// Speed, yaw and pitch of a per-step displacement (eq 8-10, with the quadrant kept).
pub fn heading(v: &V3) -> (f64, f64, f64) {
    (v.norm(), v.y.atan2(v.x), v.z.atan2(v.x.hypot(v.y)))
}

/// The displacement per step of a (speed, yaw, pitch) heading (eq 13); inverse of [`heading`].
pub fn displacement(speed: f64, yaw: f64, pitch: f64) -> V3 {
    V3::new(
        speed * pitch.cos() * yaw.cos(),
        speed * pitch.cos() * yaw.sin(),
        speed * pitch.sin(),
    )
}

/// Per-step AUV displacement when repeating `action`; `None` holds still.
pub fn auv_step(action: Option<Action>) -> V3 {
    match action {
        Some(a) => {
            let d = a.lattice_delta();
            V3::new(d[0] as f64, d[1] as f64, d[2] as f64) * LATTICE_M
        }
        None => V3::zeros(),
    }
}

/// Precomputed roll-out constants.
///
/// The roll-out only compares distances with thresholds, so it works on squared distances to
/// the obstacle box inflated by nothing (the AUV radius moves into the thresholds). The centre
/// mode is the same computation with a zero-size box. [`Predictor::g_reference`] is the literal
/// eq 11-14 with parry3d distances; tests check that both agree.
#[derive(Debug, Clone)]
pub struct Predictor {
    params: CpmParams,
    discounts: Vec<f64>,
    /// Squared thresholds on the point-to-box distance for "d <= level j"; negative: never.
    t2: [f64; 3],
    /// Score steps of the nested-interval form: G = s0 W + sum_j (s_{j+1} - s_j) W(d <= level j).
    steps: [f64; 3],
    w_all: f64,
    g_max: f64,
    /// Rating thresholds on G (eq 15), absolute.
    g_cuts: [f64; 3],
}

impl Predictor {
    pub fn new(params: CpmParams) -> Self {
        let discounts: Vec<f64> = (0..params.m).map(|k| params.gamma.powi(k as i32)).collect();
        let r = match params.distance {
            DistanceMode::Surface => params.auv_radius,
            DistanceMode::Centre => 0.0,
        };
        let t2 = params.levels.map(|l| {
            if l + r >= 0.0 {
                (l + r) * (l + r)
            } else {
                -1.0
            }
        });
        let s = params.scores;
        let steps = [s[1] - s[0], s[2] - s[1], s[3] - s[2]];
        let w_all = discounts.iter().sum();
        let g_max = params.g_max();
        let g_cuts = params.fractions.map(|f| f * g_max);
        Self {
            params,
            discounts,
            t2,
            steps,
            w_all,
            g_max,
            g_cuts,
        }
    }

    /// eq 15 with the thresholds precomputed.
    pub fn rating(&self, g: f64) -> Rating {
        if g > self.g_cuts[0] {
            Rating::A
        } else if g > self.g_cuts[1] {
            Rating::B
        } else if g > self.g_cuts[2] {
            Rating::C
        } else {
            Rating::D
        }
    }

    pub fn params(&self) -> &CpmParams {
        &self.params
    }

    pub fn g_max(&self) -> f64 {
        self.g_max
    }

    fn box_half(&self, half_extents: &V3) -> V3 {
        match self.params.distance {
            DistanceMode::Surface => *half_extents,
            DistanceMode::Centre => V3::zeros(),
        }
    }

    /// eq 11-14: the discounted distance score of one obstacle if the AUV keeps moving by
    /// `auv_step` and the obstacle by `velocity`, both per step.
    pub fn g(&self, auv: &V3, auv_step: &V3, center: &V3, velocity: &V3, half_extents: &V3) -> f64 {
        let h = self.box_half(half_extents);
        let r0 = auv - center;
        let dr = auv_step - velocity;
        let far = self.params.scores[0] * self.w_all;
        if self.t2[0] < 0.0 {
            return far;
        }
        // Slab test: a step can be within the widest band only if, on every axis, the relative
        // position is within h + level of the box. On each axis that is an interval of k (the
        // motion is linear), so only the steps in the intersection need the exact distance.
        let reach = self.t2[0].sqrt();
        let (mut lo, mut hi) = (1.0f64, self.params.m as f64);
        for i in 0..3 {
            let lim = h[i] + reach;
            if dr[i] == 0.0 {
                if r0[i].abs() > lim {
                    return far;
                }
            } else {
                let (k1, k2) = ((-lim - r0[i]) / dr[i], (lim - r0[i]) / dr[i]);
                lo = lo.max(k1.min(k2));
                hi = hi.min(k1.max(k2));
            }
        }
        if lo > hi {
            return far;
        }
        // Widen by a hair so rounding in the slab bounds can only add steps, never drop one.
        let first = ((lo - 1e-9).ceil().max(1.0)) as usize;
        let last = ((hi + 1e-9).floor() as usize).min(self.params.m as usize);
        let mut w = [0.0f64; 3];
        for k in first..=last {
            let kf = k as f64;
            let ex = ((r0.x + dr.x * kf).abs() - h.x).max(0.0);
            let ey = ((r0.y + dr.y * kf).abs() - h.y).max(0.0);
            let ez = ((r0.z + dr.z * kf).abs() - h.z).max(0.0);
            let d2 = ex * ex + ey * ey + ez * ez;
            let wk = self.discounts[k - 1];
            for j in 0..3 {
                w[j] += if d2 <= self.t2[j] { wk } else { 0.0 };
            }
        }
        far + self.steps[0] * w[0] + self.steps[1] * w[1] + self.steps[2] * w[2]
    }

    /// Whether the vehicle's sphere, moving by `auv_step` per step, comes within `guard.margin`
    /// of the obstacle's box, moving by `velocity`, in any of the first `guard.steps` steps.
    /// The box is the obstacle's own in either distance mode: contact is physical.
    pub fn contact(
        &self,
        guard: &Guard,
        auv: &V3,
        auv_step: &V3,
        center: &V3,
        velocity: &V3,
        half_extents: &V3,
    ) -> bool {
        let reach = self.params.auv_radius + guard.margin;
        let (r0, dr) = (auv - center, auv_step - velocity);
        // The box at the origin, the vehicle relative to it.
        (1..=guard.steps).any(|k| {
            point_box_distance_sq(&(r0 + dr * k as f64), &V3::zeros(), half_extents)
                <= reach * reach
        })
    }

    /// The literal eq 11-14 with parry3d distances, step by step (slow; the reference for tests).
    pub fn g_reference(
        &self,
        auv: &V3,
        auv_step: &V3,
        center: &V3,
        velocity: &V3,
        half_extents: &V3,
    ) -> f64 {
        let mut g = 0.0;
        for k in 1..=self.params.m {
            let a = auv + auv_step * k as f64;
            let c = center + velocity * k as f64;
            let d = match self.params.distance {
                DistanceMode::Centre => (a - c).norm(),
                DistanceMode::Surface => crate::geometry::sphere_box_distance(
                    &a,
                    self.params.auv_radius,
                    &c,
                    half_extents,
                ),
            };
            g += self.params.gamma.powi(k as i32 - 1) * self.params.score(d);
        }
        g
    }
}

/// Obstacle memory across frames, for the paper's two-frame velocity estimate.
#[derive(Debug, Clone, Copy)]
struct Track {
    id: u32,
    center: V3,
    tick: u32,
}

/// The CPM plugin: sonar frames (or a tracker's tracks) in, ratings out.
#[derive(Debug, Clone)]
pub struct Cpm {
    predictor: Predictor,
    tracks: Vec<Track>,
    scratch: Vec<Track>,
    /// The alpha-beta tracker run on frames fed to [`Cpm::step`] when the parameters ask for
    /// one; in the tick graph the tracker is a plugin of its own and the CPM reads its tracks.
    filter: Option<AlphaBetaTracker>,
    estimates: Vec<Estimate>,
    /// The coasting tracks of this tick, with `coasting_in_action_g`.
    coasting: Vec<Estimate>,
    /// The world box the vehicle must stay in, for the guard's escape search.
    bounds: Option<Aabb>,
}

/// One detection with its estimated velocity.
#[derive(Debug, Clone, Copy)]
pub struct Estimate {
    pub track: u32,
    pub center: V3,
    pub velocity: V3,
    pub half_extents: V3,
}

impl Tracker {
    /// The alpha-beta parameters, unless this is the paper's two-frame estimate.
    pub fn alpha_beta(&self) -> Option<AlphaBetaParams> {
        match *self {
            Tracker::TwoFrame => None,
            Tracker::AlphaBeta {
                alpha,
                beta,
                gate,
                coast,
                walls,
            } => Some(AlphaBetaParams {
                alpha,
                beta,
                gate,
                coast,
                walls,
            }),
        }
    }
}

impl Cpm {
    pub fn new(params: CpmParams) -> Self {
        let filter = params
            .tracker
            .alpha_beta()
            .map(|p| AlphaBetaTracker::new(p, 0.0));
        Self {
            predictor: Predictor::new(params),
            tracks: Vec::new(),
            scratch: Vec::new(),
            filter,
            estimates: Vec::new(),
            coasting: Vec::new(),
            bounds: None,
        }
    }

    /// The CPM of a world whose vehicle must stay inside `world`: the guard's escape search
    /// takes no way out through its walls. A tracker with `walls` reflects off `walls`
    /// ([`crate::scene::Scene::walls`]).
    pub fn within(mut self, world: Aabb, walls: Option<Aabb>) -> Self {
        self.bounds = Some(world);
        self.filter = self.filter.map(|f| f.within(walls));
        self
    }

    pub fn predictor(&self) -> &Predictor {
        &self.predictor
    }

    pub fn reset(&mut self) {
        self.tracks.clear();
        self.coasting.clear();
        if let Some(f) = self.filter.as_mut() {
            f.reset();
        }
    }

    /// Rates the frame's detections for the action that produced `pose` (held still after a
    /// reset), and every action for the action-conditioned CPM.
    pub fn step(&mut self, pose: &Pose, frame: &SonarFrame) -> CpmRatings {
        let mut out = CpmRatings::default();
        self.step_into(pose, frame, &mut out);
        out
    }

    /// [`Cpm::step`] written over `out`.
    pub fn step_into(&mut self, pose: &Pose, frame: &SonarFrame, out: &mut CpmRatings) {
        if let Some(f) = self.filter.as_mut() {
            let tracks = f.step(frame);
            return self.step_tracks_into(pose, &tracks, out);
        }
        let tick = frame.stamp.tick;
        let mut estimates = std::mem::take(&mut self.estimates);
        estimates.clear();
        self.scratch.clear();
        for d in &frame.detections {
            let z = v3(d.center);
            let velocity = match self
                .tracks
                .iter()
                .find(|t| t.id == d.track && tick > t.tick)
            {
                None => V3::zeros(),
                Some(t) => (z - t.center) / (tick - t.tick) as f64,
            };
            self.scratch.push(Track {
                id: d.track,
                center: z,
                tick,
            });
            estimates.push(Estimate {
                track: d.track,
                center: z,
                velocity,
                half_extents: v3(d.half_extents),
            });
        }
        std::mem::swap(&mut self.tracks, &mut self.scratch);
        self.rate(pose, frame.stamp, &estimates, out);
        self.estimates = estimates;
    }

    /// Rates the tracks detected in this tick's frame (`frames_since_seen == 0`), in their
    /// order, with the tracker's centres and velocities. With `coasting_in_action_g`, the
    /// coasting tracks enter the action-conditioned G too.
    pub fn step_tracks(&mut self, pose: &Pose, tracks: &Tracks) -> CpmRatings {
        let mut out = CpmRatings::default();
        self.step_tracks_into(pose, tracks, &mut out);
        out
    }

    /// [`Cpm::step_tracks`] written over `out`.
    pub fn step_tracks_into(&mut self, pose: &Pose, tracks: &Tracks, out: &mut CpmRatings) {
        let estimate = |t: &auv_schemas::TrackEstimate| Estimate {
            track: t.id,
            center: v3(t.position),
            velocity: v3(t.velocity),
            half_extents: v3(t.half_extents),
        };
        let mut estimates = std::mem::take(&mut self.estimates);
        estimates.clear();
        estimates.extend(
            tracks
                .tracks
                .iter()
                .filter(|t| t.frames_since_seen == 0)
                .map(estimate),
        );
        self.coasting.clear();
        if self.predictor.params.coasting_in_action_g {
            self.coasting.extend(
                tracks
                    .tracks
                    .iter()
                    .filter(|t| t.frames_since_seen > 0)
                    .map(estimate),
            );
        }
        self.rate(pose, tracks.stamp, &estimates, out);
        self.estimates = estimates;
    }

    fn rate(&self, pose: &Pose, stamp: Stamp, estimates: &[Estimate], out: &mut CpmRatings) {
        out.stamp = stamp;
        let ratings = &mut out.ratings;
        ratings.clear();
        let auv = v3(pose.position);
        let taken_action = pose.last_action.and_then(Action::from_index);
        let taken = auv_step(taken_action);
        let steps: [V3; NUM_ACTIONS] = Action::ALL.map(|a| auv_step(Some(a)));
        let conditioned = self.predictor.params.action_conditioned;
        let g_max = self.predictor.g_max;
        let guard = self.predictor.params.guard;
        let mut action_g = [g_max; NUM_ACTIONS];
        // G of each move against `e`, folded into the worst G of each move (the guard's lowest
        // G where the move makes contact); returns G itself, for the ratings.
        let mut per_action_g = |e: &Estimate| {
            let per_action = steps.map(|step| {
                self.predictor
                    .g(&auv, &step, &e.center, &e.velocity, &e.half_extents)
            });
            for ((worst, g), step) in action_g.iter_mut().zip(per_action).zip(&steps) {
                let contact = guard.is_some_and(|guard| {
                    self.predictor.contact(
                        &guard,
                        &auv,
                        step,
                        &e.center,
                        &e.velocity,
                        &e.half_extents,
                    )
                });
                *worst = worst.min(match guard {
                    Some(guard) if contact => guard.contact_g(g_max),
                    _ => g,
                });
            }
            per_action
        };
        for e in estimates {
            let per_action = if conditioned {
                per_action_g(e)
            } else {
                [0.0; NUM_ACTIONS]
            };
            let g = match taken_action {
                Some(a) if conditioned => per_action[a.index() as usize],
                _ => self
                    .predictor
                    .g(&auv, &taken, &e.center, &e.velocity, &e.half_extents),
            };
            ratings.push(TrackRating {
                track: e.track,
                g,
                rating: self.predictor.rating(g),
                velocity: [e.velocity.x, e.velocity.y, e.velocity.z],
            });
        }
        if conditioned {
            for e in &self.coasting {
                per_action_g(e);
            }
        }
        if let Some(guard) = guard.filter(|g| g.escape && conditioned) {
            self.mark_trapped(&guard, pose, estimates, &mut action_g);
        }
        out.action_g = conditioned.then_some(action_g);
    }
}

/// One obstacle of a standalone CPM query (`auv cpm`): two consecutive centres and a size.
#[derive(Debug, Clone, Copy)]
pub struct CpmCase {
    pub prev: V3,
    pub cur: V3,
    pub half_extents: V3,
}

/// Evaluates the CPM on one situation, without state: returns (G, rating) per obstacle.
pub fn evaluate(
    params: &CpmParams,
    auv: &V3,
    action: Action,
    obstacles: &[CpmCase],
) -> Vec<(f64, Rating)> {
    let p = Predictor::new(params.clone());
    let step = auv_step(Some(action));
    obstacles
        .iter()
        .map(|o| {
            let g = p.g(auv, &step, &o.cur, &(o.cur - o.prev), &o.half_extents);
            (g, params.rating(g))
        })
        .collect()
}

impl Cpm {
    /// The guard's escape search over the moves of `action_g` at or below the guard's G (the
    /// guarded ones, and those whose G is at its floor when that is the guard's). Each gets
    /// `contact_g - g_max * p`, where `p` ranks how well the best sequence of moves after it
    /// gets away ([`Escape::value`]): below `1 / steps` when it stays clear for all `steps`
    /// steps, the less the more room it keeps; `(steps - k) / steps` when it makes contact
    /// after `k` clear steps. The obstacles are the ones the guard reads, at their velocities.
    fn mark_trapped(
        &self,
        guard: &Guard,
        pose: &Pose,
        estimates: &[Estimate],
        action_g: &mut [f64; NUM_ACTIONS],
    ) {
        let g_max = self.predictor.g_max;
        let contact_g = guard.contact_g(g_max);
        if action_g.iter().all(|&g| g > contact_g) {
            return;
        }
        let auv = v3(pose.position);
        let radius = self.predictor.params.auv_radius;
        let horizon = guard.steps as f64;
        let reach = radius + guard.margin + ESCAPE_ROOM_M + horizon * LATTICE_M;
        let near: Vec<&Estimate> = estimates
            .iter()
            .chain(&self.coasting)
            .filter(|e| {
                let r = reach + horizon * e.velocity.norm();
                point_box_distance_sq(&auv, &e.center, &e.half_extents) <= r * r
            })
            .collect();
        let mut search = Escape {
            origin: pose.lattice,
            steps: guard.steps,
            radius,
            margin: guard.margin,
            obstacles: &near,
            bounds: self.bounds.as_ref(),
            values: rustc_hash::FxHashMap::default(),
        };
        for a in Action::ALL {
            let g = &mut action_g[a.index() as usize];
            if *g <= contact_g {
                let (clear, room) = search.first(a);
                let p = if clear < guard.steps {
                    (guard.steps - clear) as f64 / horizon
                } else {
                    (1.0 - ((room - guard.margin) / ESCAPE_ROOM_M).clamp(0.0, 1.0)) / horizon
                };
                *g = contact_g - g_max * p;
            }
        }
    }
}

/// Room beyond the guard's margin past which the escape search ranks two ways out alike.
const ESCAPE_ROOM_M: f64 = 1.0;

/// A search over the vehicle's lattice for the sequence of moves that gets furthest from the
/// obstacles' constant-velocity predictions, inside the world box.
struct Escape<'a> {
    origin: [i32; 3],
    steps: u32,
    radius: f64,
    margin: f64,
    obstacles: &'a [&'a Estimate],
    bounds: Option<&'a Aabb>,
    /// Per node (offset from `origin`, step) searched: its [`Escape::value`].
    values: rustc_hash::FxHashMap<u32, (u32, f64)>,
}

impl Escape<'_> {
    /// The value of the move `first` from the origin: `(0, room)` when it makes contact.
    fn first(&mut self, first: Action) -> (u32, f64) {
        let d = first.lattice_delta();
        let room = self.room(d, 1);
        if room > self.margin {
            self.value(d, 1, room)
        } else {
            (0, room)
        }
    }

    /// The vehicle's room at `offset` at step `k`: the distance from its sphere to the
    /// nearest predicted box; minus infinity outside the world box.
    fn room(&self, offset: [i32; 3], k: u32) -> f64 {
        let p = metres_from_lattice([0, 1, 2].map(|i| self.origin[i] + offset[i]));
        if self.bounds.is_some_and(|b| !b.contains(&p)) {
            return f64::NEG_INFINITY;
        }
        let kf = k as f64;
        let d2 = self
            .obstacles
            .iter()
            .map(|e| point_box_distance_sq(&p, &(e.center + e.velocity * kf), &e.half_extents))
            .fold(f64::INFINITY, f64::min);
        d2.sqrt() - self.radius
    }

    /// From a node clear at step `k` with `room`: the most steps some sequence stays clear
    /// (beyond the margin), up to `steps`, then the least room along the best such sequence;
    /// the larger pair wins.
    fn value(&mut self, offset: [i32; 3], k: u32, room: f64) -> (u32, f64) {
        if k == self.steps {
            return (k, room);
        }
        // Offsets are within ±ESCAPE_MAX_STEPS: 6 bits each, then the step.
        let key = offset.iter().fold(k, |acc, &o| acc << 6 | (o + 32) as u32);
        if let Some(&v) = self.values.get(&key) {
            return v;
        }
        let mut best = (k, room);
        for a in Action::ALL {
            let d = a.lattice_delta();
            let next = [0, 1, 2].map(|i| offset[i] + d[i]);
            let r = self.room(next, k + 1);
            if r > self.margin {
                let (s, b) = self.value(next, k + 1, r);
                let v = (s, b.min(room));
                if v.0 > best.0 || (v.0 == best.0 && v.1 > best.1) {
                    best = v;
                }
            }
        }
        self.values.insert(key, best);
        best
    }
}

/// The CPM node: pose and the frame in (or the tracker's tracks, with `tracks`), ratings out;
/// `world` and `walls` as for [`Cpm::within`].
pub fn node(
    params: CpmParams,
    tracks: bool,
    world: Aabb,
    walls: Option<Aabb>,
) -> crate::plugin::NodeSpec {
    use crate::plugin::{NodeSpec, Port};
    let seen = if tracks {
        Port::of::<Tracks>()
    } else {
        Port::of::<SonarFrame>()
    };
    NodeSpec::new(
        "cpm",
        vec![Port::of::<Pose>(), seen],
        Port::of::<CpmRatings>(),
        move || {
            let mut params = params.clone();
            if tracks {
                // The tracker node filters; the CPM rates what it publishes.
                params.tracker = Tracker::TwoFrame;
            }
            Box::new(Cpm::new(params).within(world, walls))
        },
    )
}

impl crate::plugin::Plugin for Cpm {
    fn reset(
        &mut self,
        stamp: Stamp,
        _seed: u64,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        Cpm::reset(self);
        crate::plugin::Plugin::step(self, stamp, inputs, out)
    }

    fn step(
        &mut self,
        _stamp: Stamp,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        let pose = inputs.get::<Pose>(0)?;
        // The node reads tracks or frames (see `node`); either drives it.
        match inputs.any(1)? {
            auv_schemas::AnyMessage::Tracks(t) => {
                self.step_tracks_into(pose, t, crate::plugin::refill(out))
            }
            _ => {
                let frame = inputs.get::<SonarFrame>(1)?;
                self.step_into(pose, frame, crate::plugin::refill(out))
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_schemas::Detection;

    use proptest::prelude::*;

    fn both_modes() -> [CpmParams; 2] {
        [
            CpmParams::default(),
            CpmParams {
                distance: DistanceMode::Centre,
                ..CpmParams::default()
            },
        ]
    }

    /// Static obstacle at a fixed distance d ahead, AUV holding still: every step scores the
    /// same band, so G = score * sum of discounts.
    #[test]
    fn one_case_in_each_rating_band_in_both_distance_modes() {
        for p in both_modes() {
            let pred = Predictor::new(p.clone());
            let w: f64 = (0..30).map(|k| 0.95f64.powi(k)).sum();
            let half = V3::repeat(0.5);
            // Surface distance = centre gap - 0.5 (box) - 0.5 (sphere); centre distance = gap.
            let offset = if p.distance == DistanceMode::Surface {
                1.0
            } else {
                0.0
            };
            for (d, score, rating) in [
                (6.0, 2.0, Rating::A),
                (4.0, 1.0, Rating::C),
                (3.0, -1.0, Rating::D),
                (1.0, -2.0, Rating::D),
            ] {
                let center = V3::new(0.0, d + offset, 0.0);
                let g = pred.g(&V3::zeros(), &V3::zeros(), &center, &V3::zeros(), &half);
                assert!((g - score * w).abs() < 1e-9, "{:?} d={d}: {g}", p.distance);
                assert_eq!(p.rating(g), rating);
            }
            // B: an obstacle closing at 0.05 m/step from 5.425 m is beyond 5 m for 8 steps, then
            // within (3.5, 5] for the remaining 22: G = 2 S(8) + (S(30) - S(8)) = 22.44.
            let center = V3::new(0.0, 5.0 + offset + 0.05 * 8.5, 0.0);
            let g = pred.g(
                &V3::zeros(),
                &V3::zeros(),
                &center,
                &V3::new(0.0, -0.05, 0.0),
                &half,
            );
            let expect: f64 = (1..=30)
                .map(|k| 0.95f64.powi(k - 1) * if k <= 8 { 2.0 } else { 1.0 })
                .sum();
            assert!((g - expect).abs() < 1e-9, "{g} vs {expect}");
            assert_eq!(p.rating(g), Rating::B);
        }
    }

    #[test]
    fn surface_mode_sees_a_long_bar_that_centre_mode_misses() {
        // A 20 m bar 1.5 m to the side of the AUV's path, centred 8 m away along it.
        let bar = V3::new(10.0, 0.5, 0.5);
        let center = V3::new(8.0, 1.5 + 0.5, 0.0);
        let [surface, centre] = both_modes().map(|p| {
            let pred = Predictor::new(p.clone());
            p.rating(pred.g(
                &V3::zeros(),
                &V3::new(0.0, 0.0, 0.0),
                &center,
                &V3::zeros(),
                &bar,
            ))
        });
        assert_eq!(surface, Rating::D);
        assert_eq!(centre, Rating::A);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
        #[test]
        fn fast_rollout_agrees_with_the_parry3d_reference(
            auv in proptest::array::uniform3(-10.0f64..10.0),
            center in proptest::array::uniform3(-10.0f64..10.0),
            vel in proptest::array::uniform3(-0.3f64..0.3),
            half in proptest::array::uniform3(0.1f64..3.0),
            action in 0u8..6,
            centre_mode in any::<bool>(),
        ) {
            let p = if centre_mode { both_modes()[1].clone() } else { both_modes()[0].clone() };
            let pred = Predictor::new(p.clone());
            let (auv, center, vel, half) = (v3(auv), v3(center), v3(vel), v3(half));
            let step = auv_step(Action::from_index(action));
            let fast = pred.g(&auv, &step, &center, &vel, &half);
            let reference = pred.g_reference(&auv, &step, &center, &vel, &half);
            if (fast - reference).abs() > 1e-9 {
                // parry3d works in f32: a step within 1e-4 m of a level may fall either side.
                let near_level = (1..=p.m).any(|k| {
                    let a = auv + step * k as f64;
                    let c = center + vel * k as f64;
                    let d = if centre_mode { (a - c).norm() } else {
                        crate::geometry::sphere_box_distance(&a, p.auv_radius, &c, &half)
                    };
                    p.levels.iter().any(|l| (d - l).abs() < 1e-4)
                });
                prop_assert!(near_level, "fast {fast} vs reference {reference}");
            }
        }
    }

    #[test]
    fn g_max_and_thresholds_match_the_paper() {
        let p = CpmParams::default();
        assert!((p.g_max() - 31.414).abs() < 1e-3, "{}", p.g_max());
        assert!((0.8 * p.g_max() - 25.13).abs() < 0.01);
        assert!((0.6 * p.g_max() - 18.85).abs() < 0.01);
        assert!((0.2 * p.g_max() - 6.28).abs() < 0.01);
        assert_eq!(p.rating(31.0), Rating::A);
        assert_eq!(p.rating(20.0), Rating::B);
        assert_eq!(p.rating(10.0), Rating::C);
        assert_eq!(p.rating(6.0), Rating::D);
        assert_eq!(p.score(5.01), 2.0);
        assert_eq!(p.score(5.0), 1.0);
        assert_eq!(p.score(3.5), -1.0);
        assert_eq!(p.score(2.0), -2.0);
    }

    #[test]
    fn heading_keeps_the_quadrant_and_reproduces_the_displacement() {
        for v in [
            V3::new(-0.1, -0.05, 0.02),
            V3::new(0.0, 0.1, -0.1),
            V3::new(0.03, -0.2, 0.0),
        ] {
            let (s, yaw, pitch) = heading(&v);
            assert!((displacement(s, yaw, pitch) - v).norm() < 1e-12, "{v:?}");
        }
    }

    #[test]
    fn far_obstacle_is_a_and_head_on_collision_is_d() {
        let p = CpmParams {
            distance: DistanceMode::Centre,
            ..CpmParams::default()
        };
        let auv = V3::new(0.0, 0.0, 6.0);
        let far = CpmCase {
            prev: V3::new(12.0, 0.0, 6.0),
            cur: V3::new(12.0, 0.0, 6.0),
            half_extents: V3::repeat(0.5),
        };
        let r = evaluate(&p, &auv, Action::MinusX, &[far]);
        assert!((r[0].0 - p.g_max()).abs() < 1e-9 && r[0].1 == Rating::A);
        // Head-on: obstacle 6 m ahead closing at 0.1 m/step while the AUV moves +y at 0.2.
        let head_on = CpmCase {
            prev: V3::new(0.0, 6.1, 6.0),
            cur: V3::new(0.0, 6.0, 6.0),
            half_extents: V3::repeat(0.5),
        };
        let (g, rating) = evaluate(&p, &auv, Action::PlusY, &[head_on])[0];
        // Centre distance after k steps: |6 - 0.3k|.
        let mut expect = 0.0;
        for k in 1..=30u32 {
            let d: f64 = (6.0 - 0.3 * k as f64).abs(); // passes through at k = 20
            let s = if d > 5.0 {
                2.0
            } else if d > 3.5 {
                1.0
            } else if d > 2.0 {
                -1.0
            } else {
                -2.0
            };
            expect += 0.95f64.powi(k as i32 - 1) * s;
        }
        assert!((g - expect).abs() < 1e-9, "{g} vs {expect}");
        assert_eq!(rating, Rating::D);
    }

    #[test]
    fn velocity_comes_from_consecutive_frames_and_is_zero_on_first_sight() {
        let mut cpm = Cpm::new(CpmParams {
            action_conditioned: true,
            ..CpmParams::default()
        });
        let pose = Pose {
            stamp: Stamp::default(),
            lattice: [0; 3],
            position: [0.0, 0.0, 6.0],
            last_action: Some(2),
        };
        let frame = |tick: u32, y: f64| SonarFrame {
            stamp: Stamp::new(0, 0, tick),
            origin: pose.position,
            detections: vec![Detection {
                track: 3,
                center: [0.0, y, 6.0],
                half_extents: [0.5; 3],
            }],
        };
        let r0 = cpm.step(&pose, &frame(0, 10.0));
        assert_eq!(r0.ratings[0].velocity, [0.0; 3]);
        let r1 = cpm.step(&pose, &frame(1, 9.9));
        assert!((r1.ratings[0].velocity[1] + 0.1).abs() < 1e-12);
        // Moving into it (+y) is worse than moving away (-y).
        let g = r1.action_g.expect("action-conditioned CPM requested");
        assert!(g[2] < g[3]);
        assert!(g.iter().all(|g| *g <= cpm.predictor().g_max()));
    }

    /// Runs a CPM over frames of one track (`None`: missed) and returns the velocity estimates.
    fn velocities(tracker: Tracker, centres: &[Option<V3>]) -> Vec<Option<V3>> {
        let mut cpm = Cpm::new(CpmParams {
            tracker,
            ..CpmParams::default()
        });
        let pose = Pose {
            stamp: Stamp::default(),
            lattice: [0; 3],
            position: [0.0, 0.0, 6.0],
            last_action: None,
        };
        centres
            .iter()
            .enumerate()
            .map(|(tick, c)| {
                let frame = SonarFrame {
                    stamp: Stamp::new(0, 0, tick as u32),
                    origin: pose.position,
                    detections: c
                        .iter()
                        .map(|c| Detection {
                            track: 7,
                            center: [c.x, c.y, c.z],
                            half_extents: [0.5; 3],
                        })
                        .collect(),
                };
                cpm.step(&pose, &frame)
                    .ratings
                    .first()
                    .map(|r| v3(r.velocity))
            })
            .collect()
    }

    /// A bouncing obstacle's true centres: velocity `v`, its x flipped at tick `flip`.
    fn bouncing(v: V3, flip: usize, n: usize) -> Vec<V3> {
        let mut c = v3([1.0, 8.0, 6.0]);
        let mut out = vec![c];
        for k in 1..n {
            let vk = if k >= flip {
                V3::new(-v.x, v.y, v.z)
            } else {
                v
            };
            c += vk;
            out.push(c);
        }
        out
    }

    #[test]
    fn alpha_beta_is_exact_without_noise_and_restarts_at_a_bounce_beyond_its_gate() {
        let v = V3::new(0.2, -0.1, 0.05);
        let truth: Vec<Option<V3>> = bouncing(v, 20, 40).into_iter().map(Some).collect();
        let tight = Tracker::AlphaBeta {
            alpha: 0.4,
            beta: 0.1,
            gate: 0.3,
            coast: 5,
            walls: false,
        };
        let est = velocities(tight, &truth);
        assert_eq!(est[0], Some(V3::zeros()), "first sight");
        for (k, e) in est.iter().enumerate().skip(1) {
            let want = if k >= 20 { V3::new(-v.x, v.y, v.z) } else { v };
            // The flip (0.4 m of residual) is beyond the gate: restarted from two centres.
            assert!((e.unwrap() - want).norm() < 1e-9, "tick {k}: {e:?}");
        }
        // Within the gate the filter converges on the new velocity instead.
        let est = velocities(Tracker::FILTERED, &truth);
        let flipped = V3::new(-v.x, v.y, v.z);
        assert!((est[21].unwrap() - flipped).norm() > 0.1, "not restarted");
        assert!((est[39].unwrap() - flipped).norm() < 0.03, "{:?}", est[39]);
    }

    #[test]
    fn alpha_beta_filters_sonar_noise_far_better_than_two_frames() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let noise = Normal::new(0.0, 0.1).unwrap();
        let v = V3::new(0.15, -0.1, 0.05);
        let truth = bouncing(v, usize::MAX, 400);
        let noisy: Vec<Option<V3>> = truth
            .iter()
            .map(|c| {
                Some(
                    c + V3::new(
                        noise.sample(&mut rng),
                        noise.sample(&mut rng),
                        noise.sample(&mut rng),
                    ),
                )
            })
            .collect();
        let rms = |est: &[Option<V3>]| {
            let e: Vec<f64> = est[20..]
                .iter()
                .map(|e| (e.unwrap() - v).norm_squared())
                .collect();
            (e.iter().sum::<f64>() / e.len() as f64).sqrt()
        };
        let two = rms(&velocities(Tracker::TwoFrame, &noisy));
        let ab = rms(&velocities(Tracker::FILTERED, &noisy));
        // Two frames: sqrt(3 * 2) * 0.1 = 0.245 m/step expected.
        assert!((0.2..0.3).contains(&two), "two-frame rms {two}");
        assert!(ab < two / 4.0, "alpha-beta rms {ab} vs two-frame {two}");
    }

    #[test]
    fn a_missed_frame_keeps_the_alpha_beta_track_and_loses_the_two_frame_one() {
        let v = V3::new(0.1, 0.0, 0.0);
        let mut c: Vec<Option<V3>> = bouncing(v, usize::MAX, 6).into_iter().map(Some).collect();
        c[3] = None;
        let ab = velocities(Tracker::FILTERED, &c);
        assert!((ab[4].unwrap() - v).norm() < 1e-9, "{:?}", ab[4]);
        let two = velocities(Tracker::TwoFrame, &c);
        assert_eq!(
            two[4],
            Some(V3::zeros()),
            "the paper's track is gone after a miss"
        );
    }

    #[test]
    fn the_paper_tracker_is_omitted_from_saved_params_and_others_round_trip() {
        let text = toml::to_string(&CpmParams::default()).unwrap();
        assert!(!text.contains("tracker"), "{text}");
        let p = CpmParams {
            tracker: Tracker::FILTERED,
            ..CpmParams::default()
        };
        let back: CpmParams = toml::from_str(&toml::to_string(&p).unwrap()).unwrap();
        assert_eq!(back, p);
        let walls = Tracker::parse("alpha-beta:0.3,0.1,2.5,15,walls").unwrap();
        assert!(matches!(walls, Tracker::AlphaBeta { walls: true, .. }));
        assert_eq!(walls.spec(), "alpha-beta:0.3,0.1,2.5,15,walls");
        assert_eq!(
            Tracker::parse("alpha-beta:0.3,0.1,2.5,15").unwrap().spec(),
            "alpha-beta:0.3,0.1,2.5,15",
            "written as before without walls"
        );
        assert!(Tracker::parse("alpha-beta:0.3,0.1,2.5,15,wall").is_err());
        let bad = CpmParams {
            tracker: Tracker::AlphaBeta {
                alpha: 1.5,
                beta: 0.1,
                gate: 0.4,
                coast: 5,
                walls: false,
            },
            ..CpmParams::default()
        };
        assert!(bad.validate().unwrap_err().contains("alpha"));
        for spec in ["paper", "filtered", "alpha-beta:0.5,0.2,0.3,2"] {
            assert_eq!(Tracker::parse(spec).unwrap().spec(), spec);
        }
        for spec in [
            "",
            "kalman",
            "alpha-beta:0.5,0.2",
            "alpha-beta:x,0.2,0.3,2",
            "alpha-beta:0.5,0.2,-1,2",
        ] {
            assert!(Tracker::parse(spec).is_err(), "{spec}");
        }
    }

    #[test]
    fn a_coasting_track_stays_in_the_action_g_only_when_asked() {
        // An obstacle 3 m ahead in +y closing at 0.1 m/step, seen for 4 frames, then missed.
        let pose = Pose {
            stamp: Stamp::default(),
            lattice: [0; 3],
            position: [0.0, 0.0, 6.0],
            last_action: None,
        };
        let frame = |tick: u32, seen: bool| SonarFrame {
            stamp: Stamp::new(0, 0, tick),
            origin: pose.position,
            detections: if seen {
                vec![Detection {
                    track: 4,
                    center: [0.0, 3.0 - 0.1 * tick as f64, 6.0],
                    half_extents: [0.5; 3],
                }]
            } else {
                vec![]
            },
        };
        let last_g = |coasting_in_action_g: bool| {
            let mut cpm = Cpm::new(CpmParams {
                tracker: Tracker::FILTERED,
                action_conditioned: true,
                coasting_in_action_g,
                ..CpmParams::default()
            });
            let mut r = CpmRatings::default();
            for tick in 0..6 {
                r = cpm.step(&pose, &frame(tick, tick < 4));
            }
            // Missed for two frames: no rating either way, the ratings follow the frame.
            assert!(r.ratings.is_empty(), "{:?}", r.ratings);
            (r.action_g.unwrap(), cpm.predictor().g_max())
        };
        let (dropped, g_max) = last_g(false);
        assert_eq!(
            dropped, [g_max; NUM_ACTIONS],
            "a lost track reads as clear water"
        );
        let (kept, _) = last_g(true);
        let toward = Action::ALL
            .iter()
            .position(|a| auv_step(Some(*a)).y > 0.0)
            .unwrap();
        assert!(
            kept[toward] < 0.2 * g_max,
            "toward the coasting obstacle: {kept:?}"
        );
        assert!(kept.iter().all(|g| *g <= g_max));
        let paper = CpmParams {
            coasting_in_action_g: true,
            ..CpmParams::default()
        };
        assert!(paper.validate().unwrap_err().contains("filtering tracker"));
        assert!(!toml::to_string(&CpmParams::default())
            .unwrap()
            .contains("coasting"));
    }

    #[test]
    fn the_guard_gives_a_move_into_contact_the_lowest_g_and_leaves_the_ratings() {
        // A cube 1.2 m from the vehicle's sphere in +y, closing at 0.3 m/step. Moving +y
        // (0.2 m/step) comes within 0.3 m of it in 2 steps, yet the cube then passes, and G
        // stays far above any shield threshold; retreating keeps it near for the whole
        // horizon, so G is lowest there.
        let pose = Pose {
            stamp: Stamp::default(),
            lattice: [0; 3],
            position: [0.0, 0.0, 6.0],
            last_action: None,
        };
        let frame = |tick: u32| SonarFrame {
            stamp: Stamp::new(0, 0, tick),
            origin: pose.position,
            detections: vec![Detection {
                track: 1,
                center: [0.0, 2.5 - 0.3 * tick as f64, 6.0],
                half_extents: [0.5; 3],
            }],
        };
        let run = |guard: Option<Guard>| {
            let mut cpm = Cpm::new(CpmParams {
                action_conditioned: true,
                guard,
                ..CpmParams::default()
            });
            cpm.step(&pose, &frame(0));
            (cpm.step(&pose, &frame(1)), cpm.predictor().g_max())
        };
        let dir = |sign: f64| {
            Action::ALL
                .iter()
                .position(|a| auv_step(Some(*a)).y * sign > 0.0)
                .unwrap()
        };
        let (plain, g_max) = run(None);
        let plain_g = plain.action_g.unwrap();
        assert!(
            plain_g[dir(1.0)] > -0.6 * g_max,
            "without the guard the move into contact clears a -0.6 shield: {plain_g:?}"
        );
        let (guarded, _) = run(Some(Guard::parse("2,0.3").unwrap()));
        let guarded_g = guarded.action_g.unwrap();
        assert_eq!(guarded_g[dir(1.0)], -g_max, "{guarded_g:?}");
        // Retreating closes at 0.1 m/step: no contact within 2 steps, G unchanged.
        assert!(plain_g[dir(-1.0)] < -0.9 * g_max, "{plain_g:?}");
        assert_eq!(guarded_g[dir(-1.0)], plain_g[dir(-1.0)]);
        assert_eq!(guarded.ratings, plain.ratings, "R2 reads G, not the guard");
        // One step is not enough to touch.
        let (one, _) = run(Some(Guard::parse("1,0.3").unwrap()));
        assert_eq!(one.action_g, plain.action_g);

        for bad in ["0,0.2", "2,-0.1", "2", "two,0.2", "2,nan"] {
            assert!(Guard::parse(bad).is_err(), "{bad}");
        }
        let g = Guard::parse("3,0.25").unwrap();
        assert_eq!(Guard::parse(&g.spec()), Ok(g));
        let below = Guard::parse("3,0.25,below").unwrap();
        assert!(below.below_floor);
        assert_eq!(Guard::parse(&below.spec()), Ok(below));
        assert!(Guard::parse("3,0.25,under").is_err());
        assert!(!toml::to_string(&CpmParams::default())
            .unwrap()
            .contains("guard"));
    }

    /// The action-conditioned G of one static or moving cube at `center` (half-extent 1 m),
    /// seen two frames apart at `velocity`, for a vehicle at the origin of a world `bounds`.
    fn escape_g(
        guard: &str,
        center: [f64; 3],
        velocity: [f64; 3],
        bounds: Option<Aabb>,
    ) -> ([f64; NUM_ACTIONS], f64) {
        let pose = Pose {
            stamp: Stamp::default(),
            lattice: [0; 3],
            position: [0.0; 3],
            last_action: None,
        };
        let frame = |tick: u32| SonarFrame {
            stamp: Stamp::new(0, 0, tick),
            origin: pose.position,
            detections: vec![Detection {
                track: 1,
                center: [0, 1, 2].map(|i| center[i] + velocity[i] * (tick as f64 - 1.0)),
                half_extents: [1.0; 3],
            }],
        };
        let mut cpm = Cpm::new(CpmParams {
            action_conditioned: true,
            guard: Some(Guard::parse(guard).unwrap()),
            ..CpmParams::default()
        });
        if let Some(b) = bounds {
            cpm = cpm.within(b, Some(b));
        }
        cpm.step(&pose, &frame(0));
        let g_max = cpm.predictor().g_max();
        (cpm.step(&pose, &frame(1)).action_g.unwrap(), g_max)
    }

    const PLUS_X: usize = 0;
    const PLUS_Y: usize = 2;
    const MINUS_Y: usize = 3;
    const PLUS_Z: usize = 4;
    const MINUS_Z: usize = 5;

    #[test]
    fn the_escape_search_tells_a_guarded_move_with_a_way_out_from_a_trapped_one() {
        // A cube whose face is 1 m beyond the vehicle's sphere in +y, closing at 0.2 m/step:
        // repeating +y touches it in 2 steps, yet after one step the vehicle can back away
        // as fast as it comes, 0.6 m clear.
        let (ahead, closing) = ([0.0, 2.5, 0.0], [0.0, -0.2, 0.0]);
        let (plain, g_max) = escape_g("8,0.25", ahead, closing, None);
        assert_eq!(plain[PLUS_Y], -g_max, "guarded: {plain:?}");
        let (escape, _) = escape_g("8,0.25,escape", ahead, closing, None);
        let room = 0.6 - 0.25;
        assert!(
            (escape[PLUS_Y] - (-g_max - g_max * (1.0 - room) / 8.0)).abs() < 1e-9,
            "a way out ranks within 1/steps below the guard's G, by its room: {escape:?}"
        );
        // Backing away is not guarded, but the cube stays within 2 m, so G is at its floor
        // too and the search ranks it: the most room, 0.75 m.
        assert!(
            (escape[MINUS_Y] - (-g_max - g_max * (1.0 - 0.75) / 8.0)).abs() < 1e-9,
            "{escape:?}"
        );
        for a in [PLUS_X, PLUS_Z, MINUS_Z] {
            // Sideways, the cube catches up in 4 steps; backing away after it still works.
            assert_eq!(plain[a], -g_max);
            assert!(escape[a] < -g_max && escape[a] > -g_max * (1.0 + 1.0 / 8.0));
        }
        // In a corridor one step wide with a wall 0.2 m behind, the vehicle backs away 2
        // steps and is then caught: 4 clear steps of 8.
        let corridor = Aabb {
            min: V3::new(-0.2, -0.2, -0.2),
            max: V3::new(0.2, 10.0, 0.2),
        };
        let (walled, _) = escape_g("8,0.25,escape", ahead, closing, Some(corridor));
        assert!(
            (walled[PLUS_Y] - (-g_max - g_max * 4.0 / 8.0)).abs() < 1e-9,
            "{walled:?}"
        );
    }

    #[test]
    fn a_trapped_move_ranks_by_how_long_it_stays_clear() {
        // A cube rising at 0.3 m/step from 0.9 m below the vehicle's sphere, faster than the
        // vehicle climbs: every move is guarded and none gets away in 8 steps. Climbing
        // closes the gap at 0.1 m/step and stays clear longest; diving, shortest.
        let (g, g_max) = escape_g("8,0.2,escape", [0.0, 0.0, -2.4], [0.0, 0.0, 0.3], None);
        let trapped = -g_max * (1.0 + 1.0 / 8.0);
        assert!(g.iter().all(|&x| x <= trapped + 1e-9), "all trapped: {g:?}");
        assert!(g[PLUS_Z] > g[PLUS_X] && g[PLUS_X] > g[MINUS_Z], "{g:?}");
        // The rich observation reads a trapped move at the guard's G, as it was trained.
        assert!(g
            .iter()
            .all(|&x| x.max(Guard::new(8, 0.2).contact_g(g_max)) == -g_max));
    }

    #[test]
    fn the_escape_search_takes_only_short_guards_and_round_trips() {
        let g = Guard::parse("8,0.2,escape").unwrap();
        assert!(g.escape && !g.below_floor);
        assert_eq!(Guard::parse(&g.spec()), Ok(g));
        let both = Guard::parse("8,0.2,below,escape").unwrap();
        assert!(both.escape && both.below_floor);
        assert_eq!(Guard::parse(&both.spec()), Ok(both));
        assert!(Guard::parse("8,0.2,escape,escape").is_err());
        let long = Guard::parse("21,0.2,escape").unwrap_err();
        assert!(long.contains("at most 20"), "{long}");
        assert!(Guard::parse("21,0.2").is_ok());
        let toml: CpmParams =
            toml::from_str("guard = { steps = 8, margin = 0.2, escape = true }").unwrap();
        assert_eq!(toml.guard, Some(g));
    }

    #[test]
    fn skirting_a_wall_floors_g_and_only_a_guard_below_the_floor_tells_contact_apart() {
        // A wall 1 m beyond the vehicle's sphere along +x, 40 m long in y: moving +y keeps
        // every step of the roll-out within the last distance level (2 m), so G is at its
        // floor without any contact; moving +x touches the wall within 8 steps.
        let pose = Pose {
            stamp: Stamp::default(),
            lattice: [0; 3],
            position: [0.0, 0.0, 6.0],
            last_action: None,
        };
        let r = CpmParams::default().auv_radius;
        let frame = |tick: u32| SonarFrame {
            stamp: Stamp::new(0, 0, tick),
            origin: pose.position,
            detections: vec![Detection {
                track: 1,
                center: [r + 1.0 + 0.5, 0.0, 6.0],
                half_extents: [0.5, 20.0, 0.5],
            }],
        };
        let dir = |axis: usize| {
            Action::ALL
                .iter()
                .position(|a| auv_step(Some(*a))[axis] > 0.0)
                .unwrap()
        };
        let run = |guard: &str| {
            let mut cpm = Cpm::new(CpmParams {
                action_conditioned: true,
                guard: Some(Guard::parse(guard).unwrap()),
                ..CpmParams::default()
            });
            cpm.step(&pose, &frame(0));
            let g_max = cpm.predictor().g_max();
            let g = cpm.step(&pose, &frame(1)).action_g.unwrap();
            (g[dir(0)] / g_max, g[dir(1)] / g_max)
        };
        let (into, along) = run("8,0.2");
        assert_eq!(into, -1.0, "contact at the floor");
        assert!((along + 1.0).abs() < 1e-9, "skirting floors G too: {along}");
        let (into, along_below) = run("8,0.2,below");
        assert_eq!(into, -2.0, "contact below the floor");
        assert_eq!(along_below, along, "G itself is unchanged");
    }
}
