//! `cpm-lookahead`: a receding-horizon planner that reads only what the AUV senses.
//!
//! Each tick it runs a time-expanded A* over the lattice for `horizon` steps, with every
//! detected obstacle moved along the CPM's inertial prediction (its estimated velocity, kept
//! constant) and inflated by a margin that grows with the look-ahead. Beyond the horizon the
//! water is assumed free, so a node at depth `horizon` costs its depth plus its lattice distance
//! to the target. It returns the first move of the best plan and plans again next tick.
//!
//! Unlike [`crate::oracle`], it never reads the obstacles' true future: bounces and turns show
//! up only when the sonar sees them. It is a planner that uses the CPM's own model in full,
//! a stronger yardstick than `cpm-greedy` and a closed-loop teacher for behaviour cloning.

use crate::geometry::{metres_from_lattice, point_box_distance_sq, sphere_box_distance, V3};
use crate::scene::Scene;
use auv_schemas::Action;
use rustc_hash::FxHashSet;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// One sensed obstacle: where it is, how it moves (per step), how big it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    pub center: V3,
    pub velocity: V3,
    pub half_extents: V3,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LookaheadParams {
    /// Steps planned ahead.
    pub horizon: u32,
    /// Steps over which obstacles move with their estimated velocity (the CPM rolls out 30);
    /// after that they are held where the prediction left them.
    pub predict: u32,
    /// Clearance added to the AUV's radius at the first step, metres.
    pub margin: f64,
    /// Clearance added per step of look-ahead, for the prediction's growing error, metres.
    pub margin_growth: f64,
    /// Node expansions per plan before giving up (the caller then falls back).
    pub max_expansions: usize,
}

impl Default for LookaheadParams {
    fn default() -> Self {
        Self {
            horizon: 60,
            predict: 30,
            margin: 0.3,
            margin_growth: 0.03,
            max_expansions: 50_000,
        }
    }
}

/// The first move of the shortest plan from `from` that clears every predicted obstacle for
/// `horizon` steps, or `None` when there is none within the expansion budget. The first move
/// is one of those whose bit is set in `allowed` (a shield's mask; `0x3f` for all).
/// A one-off [`Planner::plan`]; a caller that plans every tick keeps a [`Planner`].
pub fn plan(
    scene: &Scene,
    from: [i32; 3],
    tracks: &[Track],
    allowed: u8,
    params: &LookaheadParams,
) -> Option<Action> {
    Planner::default().plan(scene, from, tracks, allowed, params)
}

/// [`plan`] with its search buffers kept from one call to the next (no allocation once warm).
#[derive(Debug, Default)]
pub struct Planner {
    /// (lattice, depth) packed by [`node_key`]: every node looked at, free or not.
    seen: FxHashSet<u64>,
    /// Min-heap of (f, deeper first, insertion order) packed in one key; the order is unique,
    /// so it also indexes `nodes`.
    open: BinaryHeap<Reverse<u128>>,
    /// (lattice, depth, first move) by insertion order.
    nodes: Vec<([i32; 3], u32, u8)>,
    /// Every track's predicted centre at look-ahead 0..=predict, step-major.
    centres: Vec<V3>,
}

/// The largest node budget a plan may have: a search pushes at most 6 nodes an expansion, and
/// [`Planner`] numbers them in 32 bits.
pub const MAX_EXPANSIONS: usize = 100_000_000;

/// Clearances this much larger than a track's closed-form distance are decided without
/// parry3d's (f32) query; only near-contacts take the exact one, so the answer is the same.
const CLEAR_BY: f64 = 0.01;

/// A node's lattice cell and depth in one word. Nodes lie within `horizon` moves of the start,
/// so 16 bits a coordinate (taken modulo 2^16) tell them apart while `horizon < 2^15`.
fn node_key(l: [i32; 3], k: u32) -> u64 {
    l[0] as u16 as u64 | (l[1] as u16 as u64) << 16 | (l[2] as u16 as u64) << 32 | (k as u64) << 48
}

impl Planner {
    /// See [`plan`].
    pub fn plan(
        &mut self,
        scene: &Scene,
        from: [i32; 3],
        tracks: &[Track],
        allowed: u8,
        params: &LookaheadParams,
    ) -> Option<Action> {
        let target = scene.target;
        let h = |l: [i32; 3]| -> u32 { (0..3).map(|i| (target[i] - l[i]).unsigned_abs()).sum() };
        self.centres.clear();
        for k in 0..=params.predict {
            let k = k as f64;
            self.centres
                .extend(tracks.iter().map(|t| t.center + t.velocity * k));
        }
        let centres = &self.centres;
        let free = |l: [i32; 3], k: u32| {
            let p = metres_from_lattice(l);
            let k = k.min(params.predict);
            let clearance = scene.auv_radius + params.margin + params.margin_growth * k as f64;
            let near = (clearance + CLEAR_BY) * (clearance + CLEAR_BY);
            let at = &centres[k as usize * tracks.len()..][..tracks.len()];
            scene.world.contains(&p)
                && tracks.iter().zip(at).all(|(t, c)| {
                    point_box_distance_sq(&p, c, &t.half_extents) >= near
                        || sphere_box_distance(&p, clearance, c, &t.half_extents) >= 0.0
                })
        };
        let key = |f: u32, k: u32, order: u32| {
            (f as u128) << 64 | ((u32::MAX - k) as u128) << 32 | order as u128
        };
        // Every move costs one step, so all paths to (l, k) cost k: the first to reach a node
        // may keep it. Ties in f go to the deeper node, then to the order of `Action::ALL`.
        assert!(params.horizon < 1 << 15, "node_key needs horizon < 2^15");
        assert!(
            params.max_expansions <= MAX_EXPANSIONS,
            "node numbers need 32 bits"
        );
        self.seen.clear();
        self.open.clear();
        self.nodes.clear();
        for a in Action::ALL {
            let d = a.lattice_delta();
            let l = [from[0] + d[0], from[1] + d[1], from[2] + d[2]];
            if allowed >> a.index() & 1 == 1 && self.seen.insert(node_key(l, 1)) && free(l, 1) {
                self.open
                    .push(Reverse(key(1 + h(l), 1, self.nodes.len() as u32)));
                self.nodes.push((l, 1, a.index()));
            }
        }
        let mut expansions = 0;
        while let Some(Reverse(top)) = self.open.pop() {
            let (l, k, first) = self.nodes[top as u32 as usize];
            if l == target || k >= params.horizon {
                return Some(Action::ALL[first as usize]);
            }
            expansions += 1;
            if expansions > params.max_expansions {
                return None;
            }
            for a in Action::ALL {
                let d = a.lattice_delta();
                let next = [l[0] + d[0], l[1] + d[1], l[2] + d[2]];
                // `free` is a function of the node alone: a node found blocked once stays so.
                if self.seen.insert(node_key(next, k + 1)) && free(next, k + 1) {
                    self.open.push(Reverse(key(
                        k + 1 + h(next),
                        k + 1,
                        self.nodes.len() as u32,
                    )));
                    self.nodes.push((next, k + 1, first));
                }
            }
        }
        None
    }
}

/// The search written plainly (std's hash set, a tuple heap, parry3d for every distance):
/// the reference [`Planner`] is tested against and benchmarked beside. Same arguments and
/// answer as [`plan`].
pub fn plan_reference(
    scene: &Scene,
    from: [i32; 3],
    tracks: &[Track],
    allowed: u8,
    params: &LookaheadParams,
) -> Option<Action> {
    let target = scene.target;
    let h = |l: [i32; 3]| -> u32 { (0..3).map(|i| (target[i] - l[i]).unsigned_abs()).sum() };
    let free = |l: [i32; 3], k: u32| {
        let p = metres_from_lattice(l);
        let k = k.min(params.predict) as f64;
        let clearance = scene.auv_radius + params.margin + params.margin_growth * k;
        scene.world.contains(&p)
            && tracks.iter().all(|t| {
                let c = t.center + t.velocity * k;
                sphere_box_distance(&p, clearance, &c, &t.half_extents) >= 0.0
            })
    };
    let mut seen = std::collections::HashSet::new();
    let mut open = BinaryHeap::new();
    let mut order = 0u32;
    for a in Action::ALL {
        let d = a.lattice_delta();
        let l = [from[0] + d[0], from[1] + d[1], from[2] + d[2]];
        if allowed >> a.index() & 1 == 1 && free(l, 1) && seen.insert((l, 1)) {
            open.push(Reverse((1 + h(l), Reverse(1u32), order, l, a.index())));
            order += 1;
        }
    }
    let mut expansions = 0;
    while let Some(Reverse((_, Reverse(k), _, l, first))) = open.pop() {
        if l == target || k >= params.horizon {
            return Some(Action::ALL[first as usize]);
        }
        expansions += 1;
        if expansions > params.max_expansions {
            return None;
        }
        for a in Action::ALL {
            let d = a.lattice_delta();
            let next = [l[0] + d[0], l[1] + d[1], l[2] + d[2]];
            if free(next, k + 1) && seen.insert((next, k + 1)) {
                open.push(Reverse((
                    k + 1 + h(next),
                    Reverse(k + 1),
                    order,
                    next,
                    first,
                )));
                order += 1;
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::v3;
    use proptest::prelude::{prop_oneof, Just};

    const ALL: u8 = 0x3f;

    /// `multi-dynamic` goes straight along +y from start to target.
    fn scene() -> Scene {
        let s = Scene::load("multi-dynamic").unwrap();
        assert_eq!((s.start[0], s.start[2]), (s.target[0], s.target[2]));
        s
    }

    /// Closed loop against obstacles that move exactly as their tracks say: the moves, and
    /// whether the AUV ever touched an obstacle.
    fn drive(
        s: &Scene,
        tracks: &[Track],
        params: &LookaheadParams,
        steps: u32,
    ) -> (Vec<Action>, bool) {
        let mut l = s.start;
        let mut moves = Vec::new();
        let mut touched = false;
        for k in 0..steps {
            let now: Vec<Track> = tracks
                .iter()
                .map(|t| Track {
                    center: t.center + t.velocity * k as f64,
                    ..*t
                })
                .collect();
            let a = plan(s, l, &now, ALL, params).expect("a plan");
            let d = a.lattice_delta();
            l = [l[0] + d[0], l[1] + d[1], l[2] + d[2]];
            moves.push(a);
            let p = metres_from_lattice(l);
            touched |= now.iter().any(|t| {
                sphere_box_distance(&p, s.auv_radius, &(t.center + t.velocity), &t.half_extents)
                    < 0.0
            });
        }
        (moves, touched)
    }

    fn exact() -> LookaheadParams {
        LookaheadParams {
            margin: 0.0,
            margin_growth: 0.0,
            ..LookaheadParams::default()
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        /// One reused planner against the plain search, on random cubes and plates in and
        /// around the path, some touching the start, with random masks and budgets.
        #[test]
        fn the_planner_chooses_as_the_plain_search(
            cubes in proptest::collection::vec(
                ((-6.0..6.0f64, 0.0..12.0f64, -4.0..4.0f64), (-0.2..0.2f64, -0.2..0.2f64, -0.1..0.1f64), (0.2..2.5f64, 0.1..1.5f64, 0.2..2.5f64)),
                0..10,
            ),
            allowed in 0u8..64,
            budget in prop_oneof![Just(300usize), Just(3_000), Just(50_000)],
        ) {
            let s = scene();
            let p = metres_from_lattice(s.start);
            let tracks: Vec<Track> = cubes
                .iter()
                .map(|&((x, y, z), (vx, vy, vz), (hx, hy, hz))| Track {
                    center: p + v3([x, y, z]),
                    velocity: v3([vx, vy, vz]),
                    half_extents: v3([hx, hy, hz]),
                })
                .collect();
            let params = LookaheadParams { max_expansions: budget, ..LookaheadParams::default() };
            let mut planner = Planner::default();
            for _ in 0..2 {
                proptest::prop_assert_eq!(
                    planner.plan(&s, s.start, &tracks, allowed, &params),
                    plan_reference(&s, s.start, &tracks, allowed, &params)
                );
            }
        }
    }

    #[test]
    fn open_water_goes_straight_to_the_target() {
        let s = scene();
        let (moves, touched) = drive(&s, &[], &exact(), 40);
        assert!(!touched);
        assert!(moves.iter().all(|a| *a == moves[0]));
        assert_eq!(moves[0].lattice_delta()[1], 1);
    }

    #[test]
    fn a_plate_across_the_path_is_gone_around() {
        let s = scene();
        let p = metres_from_lattice(s.start);
        let plate = Track {
            center: p + v3([0.0, 2.0, 0.0]),
            velocity: V3::zeros(),
            half_extents: v3([2.0, 0.1, 2.0]),
        };
        let (moves, touched) = drive(&s, &[plate], &LookaheadParams::default(), 80);
        assert!(!touched);
        let y: i32 = moves.iter().map(|a| a.lattice_delta()[1]).sum();
        assert!(
            y as f64 * 0.2 > 2.5,
            "still behind the plate after 80 steps (y {y})"
        );
    }

    #[test]
    fn the_plan_follows_the_predicted_motion() {
        let s = scene();
        let p = metres_from_lattice(s.start);
        // A bar 1.5 m above the path, 3 m ahead, sinking 0.1 m per step: straight on meets
        // it after about 10 steps. Still, it would never be in the way.
        let sinking = Track {
            center: p + v3([0.0, 3.0, 2.0]),
            velocity: v3([0.0, 0.0, -0.1]),
            half_extents: v3([2.0, 0.5, 0.5]),
        };
        let (moves, touched) = drive(&s, &[sinking], &exact(), 40);
        assert!(!touched);
        assert!(
            moves.iter().any(|a| a.lattice_delta()[1] != 1),
            "it did not give way"
        );
        let still = Track {
            velocity: V3::zeros(),
            ..sinking
        };
        let (moves, touched) = drive(&s, &[still], &exact(), 40);
        assert!(!touched);
        assert!(
            moves.iter().all(|a| a.lattice_delta()[1] == 1),
            "no reason to turn: {moves:?}"
        );
    }

    #[test]
    fn no_plan_when_boxed_in() {
        let s = scene();
        let boxed = Track {
            center: metres_from_lattice(s.start),
            velocity: V3::zeros(),
            half_extents: v3([1.5, 1.5, 1.5]),
        };
        assert_eq!(
            plan(&s, s.start, &[boxed], ALL, &LookaheadParams::default()),
            None
        );
    }

    #[test]
    fn the_first_move_honours_the_mask() {
        let s = scene();
        let plus_y = Action::PlusY.index();
        let a = plan(&s, s.start, &[], ALL & !(1 << plus_y), &exact()).unwrap();
        assert_ne!(a, Action::PlusY);
        assert_eq!(plan(&s, s.start, &[], 0, &exact()), None);
    }

    /// On `basic` the first pillar stands 7 m ahead on the straight line: the detour round it
    /// takes more node expansions than the default budget, so the planner gives up there
    /// (and its caller falls back) unless it is given a larger one (`cpm-lookahead:200000`).
    #[test]
    fn the_first_pillar_of_basic_needs_more_than_the_default_budget() {
        let s = Scene::load("basic").unwrap();
        let tracks: Vec<Track> = s
            .obstacles
            .iter()
            .map(|o| Track {
                center: o.center,
                velocity: V3::zeros(),
                half_extents: o.half_extents,
            })
            .collect();
        let default = LookaheadParams::default();
        assert_eq!(plan(&s, s.start, &tracks, ALL, &default), None);
        let wide = LookaheadParams {
            max_expansions: 200_000,
            ..default
        };
        let (moves, touched) = drive(&s, &tracks, &wide, 60);
        assert!(!touched);
        let y: i32 = moves.iter().map(|a| a.lattice_delta()[1]).sum();
        assert!(
            y as f64 * 0.2 > 9.0,
            "still behind the pillar after 60 steps (y {y})"
        );
    }
}
