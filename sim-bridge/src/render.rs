//! A tiny top-down RGB rasterizer for the planar world: convex polygons and discs sampled at
//! pixel centres into an `[H, W, 3]` u8 buffer. No external renderer, no anti-aliasing.

use crate::contact::{
    PEG_LEN, PEG_WIDTH, PUCK_RADIUS, SLOT_DEPTH, SLOT_WIDTH, WALL_HALF, WALL_THICK,
};
use crate::geom::{Pose2, Vec2};
use crate::kinematics::{joint_points, tool_pose, NUM_JOINTS};

/// An RGB colour.
pub type Rgb = [u8; 3];
/// Background (table).
pub const BACKGROUND: Rgb = [40, 40, 40];
/// Wall around the slot.
pub const WALL: Rgb = [130, 130, 130];
/// Slot channel.
pub const SLOT: Rgb = [110, 20, 20];
/// Arm links.
pub const LINK: Rgb = [60, 120, 220];
/// Gripper palm and fingers.
pub const GRIPPER: Rgb = [235, 200, 40];
/// Peg body.
pub const PEG: Rgb = [40, 200, 60];
/// Peg head (the end to insert).
pub const PEG_HEAD: Rgb = [200, 255, 200];
/// A target zone while dark.
pub const ZONE: Rgb = [90, 70, 130];
/// The cued target zone while lit.
pub const ZONE_LIT: Rgb = [255, 70, 200];
/// The puck to carry.
pub const PUCK: Rgb = [255, 140, 0];

/// World window shown by the camera: x ∈ [X_MIN, X_MIN + SPAN], y ∈ [Y_MAX - SPAN, Y_MAX].
pub const X_MIN: f32 = -0.8;
/// Top edge of the camera window (m).
pub const Y_MAX: f32 = 1.3;
/// Side length of the square camera window (m).
pub const SPAN: f32 = 1.6;
/// Width of the arm links (m).
const LINK_WIDTH: f32 = 0.045;

/// A square RGB image being drawn, row-major `[size, size, 3]`.
pub struct Canvas {
    /// Side length in pixels.
    pub size: usize,
    /// Pixel bytes.
    pub data: Vec<u8>,
}

impl Canvas {
    /// A canvas of `size × size` pixels filled with the background.
    pub fn new(size: usize) -> Self {
        let mut c = Canvas {
            size,
            data: vec![0; size * size * 3],
        };
        c.clear();
        c
    }

    /// Fill with the background colour.
    pub fn clear(&mut self) {
        for px in self.data.chunks_exact_mut(3) {
            px.copy_from_slice(&BACKGROUND);
        }
    }

    /// The pixel (row, col) containing world point `p` (may be outside the image).
    pub fn pixel_of(&self, p: Vec2) -> (isize, isize) {
        let s = SPAN / self.size as f32;
        (
            ((Y_MAX - p.y) / s).floor() as isize,
            ((p.x - X_MIN) / s).floor() as isize,
        )
    }

    /// The colour at (row, col).
    pub fn get(&self, row: usize, col: usize) -> Rgb {
        let i = (row * self.size + col) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// Fill every pixel whose centre satisfies `inside`, within the world bounding box.
    fn fill_where(&mut self, lo: Vec2, hi: Vec2, color: Rgb, inside: impl Fn(Vec2) -> bool) {
        let n = self.size as isize;
        let s = SPAN / self.size as f32;
        let (r0, c0) = self.pixel_of(Vec2::new(lo.x, hi.y));
        let (r1, c1) = self.pixel_of(Vec2::new(hi.x, lo.y));
        for r in r0.max(0)..=r1.min(n - 1) {
            let y = Y_MAX - (r as f32 + 0.5) * s;
            for c in c0.max(0)..=c1.min(n - 1) {
                let x = X_MIN + (c as f32 + 0.5) * s;
                if inside(Vec2::new(x, y)) {
                    let i = (r as usize * self.size + c as usize) * 3;
                    self.data[i..i + 3].copy_from_slice(&color);
                }
            }
        }
    }

    /// Fill a convex polygon given counter-clockwise or clockwise.
    pub fn fill_convex(&mut self, pts: &[Vec2], color: Rgb) {
        let mut lo = Vec2::new(f32::MAX, f32::MAX);
        let mut hi = Vec2::new(f32::MIN, f32::MIN);
        for p in pts {
            lo = Vec2::new(lo.x.min(p.x), lo.y.min(p.y));
            hi = Vec2::new(hi.x.max(p.x), hi.y.max(p.y));
        }
        let n = pts.len();
        self.fill_where(lo, hi, color, |q| {
            let (mut pos, mut neg) = (false, false);
            for i in 0..n {
                let c = (pts[(i + 1) % n] - pts[i]).cross(q - pts[i]);
                pos |= c > 0.0;
                neg |= c < 0.0;
            }
            !(pos && neg)
        });
    }

    /// Fill the rectangle `[x0, x1] × [y0, y1]` of `frame`'s local coordinates.
    pub fn fill_box(&mut self, frame: &Pose2, x0: f32, x1: f32, y0: f32, y1: f32, color: Rgb) {
        let pts = [
            frame.to_world(Vec2::new(x0, y0)),
            frame.to_world(Vec2::new(x1, y0)),
            frame.to_world(Vec2::new(x1, y1)),
            frame.to_world(Vec2::new(x0, y1)),
        ];
        self.fill_convex(&pts, color);
    }

    /// Fill a disc.
    pub fn fill_disc(&mut self, c: Vec2, r: f32, color: Rgb) {
        let e = Vec2::new(r, r);
        self.fill_where(c - e, c + e, color, |q| (q - c).dot(q - c) <= r * r);
    }

    /// Draw the wall with its slot channel (slot frame: +x = insertion direction).
    pub fn draw_slot(&mut self, slot: &Pose2) {
        self.fill_box(slot, 0.0, WALL_THICK, -WALL_HALF, WALL_HALF, WALL);
        let s = SLOT_WIDTH * 0.5;
        self.fill_box(slot, 0.0, SLOT_DEPTH, -s, s, SLOT);
    }

    /// Draw the peg (centre pose, heading = tail → head); the head's last 5 cm in a lighter colour.
    pub fn draw_peg(&mut self, peg: &Pose2) {
        let (hl, hw) = (PEG_LEN * 0.5, PEG_WIDTH * 0.5);
        self.fill_box(peg, -hl, hl - 0.05, -hw, hw, PEG);
        self.fill_box(peg, hl - 0.05, hl, -hw, hw, PEG_HEAD);
    }

    /// Draw a target zone.
    pub fn draw_zone(&mut self, c: Vec2, r: f32, lit: bool) {
        self.fill_disc(c, r, if lit { ZONE_LIT } else { ZONE });
    }

    /// Draw the puck.
    pub fn draw_puck(&mut self, c: Vec2) {
        self.fill_disc(c, PUCK_RADIUS, PUCK);
    }

    /// Draw the arm links and the gripper (opening shrinks with `grip` ∈ [0, 1]).
    pub fn draw_arm(&mut self, q: &[f32; NUM_JOINTS], grip: f32) {
        let pts = joint_points(q);
        let hw = LINK_WIDTH * 0.5;
        let mut a = 0.0;
        for i in 0..NUM_JOINTS {
            a += q[i];
            let len = (pts[i + 1] - pts[i]).norm();
            self.fill_box(&Pose2::at(pts[i], a), -hw, len, -hw, hw, LINK);
        }
        let tool = tool_pose(q);
        // Palm across the heading behind the fingers, fingers either side of the centre.
        let open = 0.045 - 0.02 * grip.clamp(0.0, 1.0);
        self.fill_box(&tool, -0.045, -0.03, -open - 0.012, open + 0.012, GRIPPER);
        for side in [-1.0, 1.0] {
            let y = side * open;
            self.fill_box(&tool, -0.045, 0.035, y - 0.008, y + 0.008, GRIPPER);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disc_and_box_land_where_expected() {
        let mut c = Canvas::new(64);
        c.fill_disc(Vec2::new(0.0, 0.5), 0.05, PUCK);
        let (r, col) = c.pixel_of(Vec2::new(0.0, 0.5));
        assert_eq!(c.get(r as usize, col as usize), PUCK);
        assert_eq!(c.get(0, 0), BACKGROUND);
        let f = Pose2::new(0.4, 1.0, 0.3);
        c.fill_box(&f, -0.1, 0.1, -0.05, 0.05, WALL);
        let (r, col) = c.pixel_of(f.pos());
        assert_eq!(c.get(r as usize, col as usize), WALL);
    }
}
