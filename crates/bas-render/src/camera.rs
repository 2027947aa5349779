//! The pinhole camera (view and projection, wgpu's clip space) and the light.

use glam::{Mat4, Vec3};

/// Pinhole camera looking from `eye` at `target`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub eye: [f32; 3],
    pub target: [f32; 3],
    pub up: [f32; 3],
    pub fov_y_deg: f32,
    pub near: f32,
    pub far: f32,
}

impl Camera {
    /// Unit (right, up, forward) axes. If `up` is parallel to the view direction (a top-down view
    /// with Z-up), world Y, then X, stands in for it so the basis stays defined.
    pub(crate) fn basis(&self) -> (Vec3, Vec3, Vec3) {
        // `v / |v|`, not glam's `normalize` (which multiplies by the reciprocal): the same bits as
        // the renders the reference carrier was trained on.
        let unit = |v: Vec3| v / v.length();
        let f = unit(Vec3::from(self.target) - Vec3::from(self.eye));
        let right = [Vec3::from(self.up), Vec3::Y, Vec3::X]
            .into_iter()
            .map(|up| f.cross(up))
            .find(|s| s.dot(*s) > 1e-12)
            .map_or(Vec3::X, unit);
        (right, right.cross(f), f)
    }

    /// View matrix (world to camera; the camera looks down its -Z).
    pub fn view(&self) -> Mat4 {
        let (s, u, f) = self.basis();
        let e = Vec3::from(self.eye);
        Mat4::from_cols_array_2d(&[
            [s.x, u.x, -f.x, 0.0],
            [s.y, u.y, -f.y, 0.0],
            [s.z, u.z, -f.z, 0.0],
            [-s.dot(e), -u.dot(e), f.dot(e), 1.0],
        ])
    }

    /// Projection times view for the given width/height aspect, with wgpu's clip space (z in 0..1).
    pub fn view_proj(&self, aspect: f32) -> Mat4 {
        let t = 1.0 / (0.5 * self.fov_y_deg.to_radians()).tan();
        let (n, f) = (self.near, self.far);
        let proj = Mat4::from_cols_array_2d(&[
            [t / aspect, 0.0, 0.0, 0.0],
            [0.0, t, 0.0, 0.0],
            [0.0, 0.0, f / (n - f), -1.0],
            [0.0, 0.0, n * f / (n - f), 0.0],
        ]);
        proj * self.view()
    }

    /// Where a world point lands in a `width` x `height` image: `(x, y, depth)` with x right, y down,
    /// row 0 at the top, in continuous pixel units (pixel `(i, j)` covers `[i, i+1) x [j, j+1)`), and
    /// depth in metres along the camera axis, the quantity [`Frame::depth`](crate::Frame::depth) holds. `None` if the point
    /// is outside the view frustum (off-image, nearer than `near` or farther than `far`).
    pub fn project(&self, world: [f32; 3], width: u32, height: u32) -> Option<(f32, f32, f32)> {
        let clip = self.view_proj(width as f32 / height as f32) * Vec3::from(world).extend(1.0);
        let depth = clip[3];
        if !(self.near..=self.far).contains(&depth) {
            return None;
        }
        let (nx, ny) = (clip[0] / depth, clip[1] / depth);
        if nx.abs() > 1.0 || ny.abs() > 1.0 {
            return None;
        }
        Some((0.5 * (nx + 1.0) * width as f32, 0.5 * (1.0 - ny) * height as f32, depth))
    }
}

/// One directional light plus ambient, shaded Blinn-Phong.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Linear ambient colour, multiplied by the surface colour.
    pub ambient: [f32; 3],
    /// Direction the light travels (from the light into the scene); need not be unit length.
    pub direction: [f32; 3],
    pub color: [f32; 3],
    pub intensity: f32,
}

impl Default for Lighting {
    /// White light from above, slightly front-left of a camera at -X or -Y looking at the table.
    fn default() -> Lighting {
        Lighting {
            ambient: [0.3; 3],
            direction: [0.35, 0.45, -0.82],
            color: [1.0; 3],
            intensity: 0.8,
        }
    }
}
