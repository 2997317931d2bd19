//! Units, the lattice and the geometric queries (parry3d) shared by the plugins.

use nalgebra::Vector3;
use parry3d::math::Vector as PVec;
use parry3d::query::{PointQuery, Ray, RayCast};
use parry3d::shape::Cuboid;

pub type V3 = Vector3<f64>;

/// Edge of the vehicle's motion lattice, metres (SPEC §1).
pub const LATTICE_M: f64 = 0.2;

pub fn v3(a: [f64; 3]) -> V3 {
    V3::new(a[0], a[1], a[2])
}

pub fn arr(v: &V3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

pub fn metres_from_lattice(l: [i32; 3]) -> V3 {
    V3::new(
        l[0] as f64 * LATTICE_M,
        l[1] as f64 * LATTICE_M,
        l[2] as f64 * LATTICE_M,
    )
}

/// The lattice point at `p`, or `None` if `p` is not on the lattice (within 1e-6 lattice units).
pub fn lattice_from_metres(p: &V3) -> Option<[i32; 3]> {
    let mut out = [0; 3];
    for i in 0..3 {
        let q = p[i] / LATTICE_M;
        let r = q.round();
        if (q - r).abs() > 1e-6 || r.abs() > i32::MAX as f64 {
            return None;
        }
        out[i] = r as i32;
    }
    Some(out)
}

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: V3,
    pub max: V3,
}

impl Aabb {
    pub fn contains(&self, p: &V3) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    pub fn size(&self) -> V3 {
        self.max - self.min
    }

    /// The `bounce` law (SPEC §3): a box of half-extents `half` whose centre has moved past a
    /// face of this region comes back off it, mirrored, with that axis's velocity turned
    /// inwards. Once per axis, so for a move shorter than the region; an axis the box does not
    /// fit is left alone.
    pub fn reflect(&self, half: &V3, center: &mut V3, velocity: &mut V3) {
        for i in 0..3 {
            let (lo, hi) = (self.min[i] + half[i], self.max[i] - half[i]);
            if lo > hi {
                continue;
            }
            if center[i] < lo {
                center[i] = 2.0 * lo - center[i];
                velocity[i] = velocity[i].abs();
            } else if center[i] > hi {
                center[i] = 2.0 * hi - center[i];
                velocity[i] = -velocity[i].abs();
            }
        }
    }

    pub fn center(&self) -> V3 {
        (self.min + self.max) * 0.5
    }
}

fn pvec(v: &V3) -> PVec {
    PVec::new(v.x as f32, v.y as f32, v.z as f32)
}

/// Distance from the surface of a sphere to an axis-aligned box; <= 0 when they intersect.
pub fn sphere_box_distance(sphere: &V3, radius: f64, box_center: &V3, half_extents: &V3) -> f64 {
    point_box_distance(sphere, box_center, half_extents) - radius
}

/// Distance from a point to a solid axis-aligned box (0 inside).
pub fn point_box_distance(p: &V3, box_center: &V3, half_extents: &V3) -> f64 {
    let cuboid = Cuboid::new(pvec(half_extents));
    cuboid.distance_to_local_point(pvec(&(p - box_center)), true) as f64
}

/// Squared distance from a point to a solid axis-aligned box, in closed form (hot paths: sonar
/// range gating, detection ordering). Tests check it against parry3d.
pub fn point_box_distance_sq(p: &V3, box_center: &V3, half_extents: &V3) -> f64 {
    let mut d2 = 0.0;
    for i in 0..3 {
        let e = ((p[i] - box_center[i]).abs() - half_extents[i]).max(0.0);
        d2 += e * e;
    }
    d2
}

/// The collision test of SPEC §3: the AUV sphere intersects the box.
pub fn sphere_hits_box(sphere: &V3, radius: f64, box_center: &V3, half_extents: &V3) -> bool {
    sphere_box_distance(sphere, radius, box_center, half_extents) < 0.0
}

/// True when the segment `from -> to` passes through the box (used for sonar occlusion).
pub fn segment_hits_box(from: &V3, to: &V3, box_center: &V3, half_extents: &V3) -> bool {
    let cuboid = Cuboid::new(pvec(half_extents));
    let d = to - from;
    let len = d.norm();
    if len == 0.0 {
        return false;
    }
    let ray = Ray::new(pvec(&(from - box_center)), pvec(&(d / len)));
    cuboid.intersects_local_ray(&ray, len as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lattice_round_trip_is_exact() {
        let p = metres_from_lattice([0, 250, 30]);
        assert_eq!(lattice_from_metres(&p), Some([0, 250, 30]));
        assert_eq!(lattice_from_metres(&V3::new(0.1, 0.0, 0.0)), None);
        assert_eq!(
            lattice_from_metres(&V3::new(-9.0, 53.0, 14.0)),
            Some([-45, 265, 70])
        );
    }

    #[test]
    fn sphere_box_distance_matches_hand_values() {
        let half = V3::new(1.0, 1.0, 1.0);
        let c = V3::zeros();
        assert!((sphere_box_distance(&V3::new(4.0, 0.0, 0.0), 0.5, &c, &half) - 2.5).abs() < 1e-6);
        // corner direction: distance to (1,1,1) from (2,2,2) is sqrt(3)
        let d = sphere_box_distance(&V3::new(2.0, 2.0, 2.0), 0.5, &c, &half);
        assert!((d - (3f64.sqrt() - 0.5)).abs() < 1e-5);
        assert!(sphere_hits_box(&V3::new(1.4, 0.0, 0.0), 0.5, &c, &half));
        assert!(!sphere_hits_box(&V3::new(1.6, 0.0, 0.0), 0.5, &c, &half));
        assert!(sphere_hits_box(&V3::zeros(), 0.5, &c, &half));
    }

    #[test]
    fn closed_form_point_box_distance_matches_parry3d() {
        let half = V3::new(1.0, 0.5, 2.0);
        let c = V3::new(0.3, -1.0, 2.0);
        for i in 0..200 {
            let f = i as f64;
            let p = V3::new(
                (f * 0.7).sin() * 5.0,
                (f * 1.3).cos() * 5.0,
                (f * 0.11).sin() * 6.0,
            );
            let exact = point_box_distance_sq(&p, &c, &half).sqrt();
            assert!(
                (exact - point_box_distance(&p, &c, &half)).abs() < 1e-5,
                "{p:?}"
            );
        }
    }

    #[test]
    fn segments_are_blocked_only_by_boxes_on_them() {
        let half = V3::new(0.5, 0.5, 0.5);
        let from = V3::new(0.0, 0.0, 0.0);
        let to = V3::new(0.0, 10.0, 0.0);
        assert!(segment_hits_box(&from, &to, &V3::new(0.0, 5.0, 0.0), &half));
        assert!(!segment_hits_box(
            &from,
            &to,
            &V3::new(2.0, 5.0, 0.0),
            &half
        ));
        assert!(!segment_hits_box(
            &from,
            &to,
            &V3::new(0.0, 12.0, 0.0),
            &half
        ));
    }
}
