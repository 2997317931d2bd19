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

use crate::geometry::{metres_from_lattice, sphere_box_distance, V3};
use crate::scene::Scene;
use auv_schemas::Action;
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashSet};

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
pub fn plan(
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
                sphere_box_distance(&p, clearance, &(t.center + t.velocity * k), &t.half_extents)
                    >= 0.0
            })
    };
    // Every move costs one step, so all paths to (l, k) cost k: the first to reach a node may
    // keep it. Ties in f go to the deeper node, then to the order of `Action::ALL`.
    let mut seen: HashSet<([i32; 3], u32)> = HashSet::new();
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
