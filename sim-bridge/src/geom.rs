//! 2-D geometry for the planar world: points, rigid poses (SE(2)) and angle wrapping.
//! Angles are radians, counter-clockwise; a pose's heading is its local +x axis.

use std::f32::consts::PI;
use std::ops::{Add, Mul, Sub};

/// A point or vector in the plane.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Vec2 {
    /// x coordinate (m).
    pub x: f32,
    /// y coordinate (m).
    pub y: f32,
}

impl Vec2 {
    /// A vector from its coordinates.
    pub const fn new(x: f32, y: f32) -> Self {
        Vec2 { x, y }
    }
    /// The unit vector at angle `a`.
    pub fn from_angle(a: f32) -> Self {
        Vec2::new(a.cos(), a.sin())
    }
    /// Dot product.
    pub fn dot(self, o: Vec2) -> f32 {
        self.x * o.x + self.y * o.y
    }
    /// z component of the 3-D cross product.
    pub fn cross(self, o: Vec2) -> f32 {
        self.x * o.y - self.y * o.x
    }
    /// Euclidean length.
    pub fn norm(self) -> f32 {
        self.dot(self).sqrt()
    }
    /// This vector rotated by +90°.
    pub fn perp(self) -> Vec2 {
        Vec2::new(-self.y, self.x)
    }
    /// This vector rotated by `a`.
    pub fn rotate(self, a: f32) -> Vec2 {
        let (s, c) = a.sin_cos();
        Vec2::new(c * self.x - s * self.y, s * self.x + c * self.y)
    }
}

impl Add for Vec2 {
    type Output = Vec2;
    fn add(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x + o.x, self.y + o.y)
    }
}

impl Sub for Vec2 {
    type Output = Vec2;
    fn sub(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x - o.x, self.y - o.y)
    }
}

impl Mul<f32> for Vec2 {
    type Output = Vec2;
    fn mul(self, k: f32) -> Vec2 {
        Vec2::new(self.x * k, self.y * k)
    }
}

/// A rigid planar pose: position and heading.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Pose2 {
    /// x position (m).
    pub x: f32,
    /// y position (m).
    pub y: f32,
    /// Heading (rad).
    pub theta: f32,
}

impl Pose2 {
    /// A pose from its components.
    pub const fn new(x: f32, y: f32, theta: f32) -> Self {
        Pose2 { x, y, theta }
    }
    /// A pose from a position and heading.
    pub fn at(p: Vec2, theta: f32) -> Self {
        Pose2::new(p.x, p.y, theta)
    }
    /// The position.
    pub fn pos(&self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }
    /// The unit heading vector.
    pub fn dir(&self) -> Vec2 {
        Vec2::from_angle(self.theta)
    }
    /// A local point mapped to world coordinates.
    pub fn to_world(&self, p: Vec2) -> Vec2 {
        self.pos() + p.rotate(self.theta)
    }
    /// A world point mapped to local coordinates.
    pub fn to_local(&self, p: Vec2) -> Vec2 {
        (p - self.pos()).rotate(-self.theta)
    }
    /// `self ∘ other`: `other` expressed in `self`'s frame, mapped to the world.
    pub fn compose(&self, other: &Pose2) -> Pose2 {
        Pose2::at(
            self.to_world(other.pos()),
            wrap_angle(self.theta + other.theta),
        )
    }
    /// The inverse transform.
    pub fn inverse(&self) -> Pose2 {
        let p = (Vec2::default() - self.pos()).rotate(-self.theta);
        Pose2::at(p, wrap_angle(-self.theta))
    }
    /// This pose shifted by `(dx, dy, dtheta)` in world coordinates.
    pub fn offset(&self, dx: f32, dy: f32, dtheta: f32) -> Pose2 {
        Pose2::new(self.x + dx, self.y + dy, wrap_angle(self.theta + dtheta))
    }
}

/// `a` wrapped into (-π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let mut r = a % (2.0 * PI);
    if r > PI {
        r -= 2.0 * PI;
    } else if r <= -PI {
        r += 2.0 * PI;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compose_inverse_is_identity() {
        let a = Pose2::new(0.3, -0.2, 1.1);
        let b = Pose2::new(-0.5, 0.7, -2.5);
        let r = a.inverse().compose(&a.compose(&b));
        assert!((r.x - b.x).abs() < 1e-5 && (r.y - b.y).abs() < 1e-5);
        assert!(wrap_angle(r.theta - b.theta).abs() < 1e-5);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-5);
        let p = Vec2::new(0.1, 0.2);
        let q = a.to_local(a.to_world(p));
        assert!((q - p).norm() < 1e-6);
    }
}
