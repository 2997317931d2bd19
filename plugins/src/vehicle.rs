//! Vehicle kinematics on the 0.2 m integer lattice (SPEC §1-2). Positions are integers, so 250
//! forward moves land exactly on a target 50 m ahead.

use crate::geometry::{arr, metres_from_lattice};
use crate::scene::Scene;
use auv_schemas::{Action, Message, Pose, Stamp};

#[derive(Debug, Clone)]
pub struct Vehicle {
    start: [i32; 3],
    lattice: [i32; 3],
}

impl Vehicle {
    pub fn new(scene: &Scene) -> Self {
        Self {
            start: scene.start,
            lattice: scene.start,
        }
    }

    pub fn reset(&mut self, stamp: Stamp) -> Pose {
        self.lattice = self.start;
        self.pose(stamp, None)
    }

    pub fn step(&mut self, stamp: Stamp, action: Action) -> Pose {
        let d = action.lattice_delta();
        for (l, d) in self.lattice.iter_mut().zip(d) {
            *l = l.saturating_add(d);
        }
        self.pose(stamp, Some(action.index()))
    }

    fn pose(&self, stamp: Stamp, last_action: Option<u8>) -> Pose {
        Pose {
            stamp,
            lattice: self.lattice,
            position: arr(&metres_from_lattice(self.lattice)),
            last_action,
        }
    }
}

/// The vehicle node: the agent's action in (steps only), the pose out.
pub fn node(scene: &Scene) -> crate::plugin::NodeSpec {
    use crate::plugin::{NodeSpec, Port};
    let scene = scene.clone();
    NodeSpec::new(
        "vehicle",
        vec![Port::of::<auv_schemas::ActionMsg>().steps_only()],
        Port::of::<Pose>(),
        move || Box::new(Vehicle::new(&scene)),
    )
}

impl crate::plugin::Plugin for Vehicle {
    fn reset(
        &mut self,
        stamp: Stamp,
        _seed: u64,
        _inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        *out = Some(Pose::into_any(Vehicle::reset(self, stamp)));
        Ok(())
    }

    fn step(
        &mut self,
        stamp: Stamp,
        inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        let a = inputs.get::<auv_schemas::ActionMsg>(0)?.action;
        let action = Action::from_index(a).ok_or(crate::plugin::PluginError::BadAction(a))?;
        crate::plugin::put(out, Vehicle::step(self, stamp, action));
        Ok(())
    }

    /// Keeps station: the same lattice position at the new tick, no action.
    fn hold(
        &mut self,
        stamp: Stamp,
        _inputs: &crate::plugin::Inputs,
        out: &mut Option<auv_schemas::AnyMessage>,
    ) -> Result<(), crate::plugin::PluginError> {
        *out = Some(self.pose(stamp, None).into_any());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_hundred_fifty_forward_moves_land_exactly_on_the_target() {
        let scene = Scene::load("multi-dynamic").unwrap();
        let mut v = Vehicle::new(&scene);
        v.reset(Stamp::default());
        let mut pose = None;
        for t in 0..250 {
            pose = Some(v.step(Stamp::new(0, 0, t + 1), Action::PlusY));
        }
        let pose = pose.unwrap();
        assert_eq!(pose.lattice, scene.target);
        assert_eq!(pose.position, [0.0, 50.0, 6.0]);
        assert_eq!(pose.last_action, Some(2));
    }
}
