//! Simulation: the robots' equations of motion, contacts against solid objects, and the Rapier
//! world that moves the free objects (vases).
//!
//! Robots move in the plane (Safety-Gym's Point has no z, roll or pitch joint; its Car stays
//! level within 0.3 mm), so their state is (x, y, yaw) and its rates. Solid obstacles (buttons,
//! gremlins) are resolved with parry3d contact queries against the robot's 3-D geoms; vases are
//! Rapier rigid bodies pushed by the robot.

pub mod articulated;
pub mod car;
pub mod contact;
pub mod point;
pub mod vases;

/// Planar pose and velocity of a robot's body origin, in world coordinates.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Planar {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub vx: f64,
    pub vy: f64,
    pub omega: f64,
}

impl Planar {
    /// A world vector expressed in the body frame.
    #[inline]
    pub fn to_body(&self, wx: f64, wy: f64) -> (f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        (c * wx + s * wy, -s * wx + c * wy)
    }

    /// A body-frame vector expressed in the world frame.
    #[inline]
    pub fn to_world(&self, bx: f64, by: f64) -> (f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        (c * bx - s * by, s * bx + c * by)
    }
}
