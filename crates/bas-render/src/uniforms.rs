//! The uniform and vertex layouts the shader (`shader.wgsl`) reads, byte for byte.

use crate::{Draw, Pattern};
use bytemuck::{Pod, Zeroable};
use glam::{Mat4, Vec3};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(crate) struct Vertex {
    pub(crate) position: [f32; 3],
    pub(crate) normal: [f32; 3],
    pub(crate) uv: [f32; 2],
}

/// Matches `FrameUniform` in the shader.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(crate) struct FrameUniform {
    pub(crate) view_proj: [[f32; 4]; 4],
    pub(crate) eye: [f32; 4],
    pub(crate) forward: [f32; 4],
    /// Unit vector towards the light.
    pub(crate) to_light: [f32; 4],
    /// Colour times intensity.
    pub(crate) light: [f32; 4],
    pub(crate) ambient: [f32; 4],
}

/// Matches `DrawUniform` in the shader (WGSL size 176: mat3x3 columns are padded to vec4).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(crate) struct DrawUniform {
    pub(crate) model: [[f32; 4]; 4],
    pub(crate) normal: [[f32; 4]; 3],
    pub(crate) color: [f32; 4],
    pub(crate) pattern_color: [f32; 4],
    /// x: scale, y: noise amount, z: specular, w: shininess.
    pub(crate) params: [f32; 4],
    pub(crate) kind: u32,
    pub(crate) object_id: u32,
    pub(crate) _pad: [u32; 2],
}

impl DrawUniform {
    pub(crate) fn new(d: &Draw) -> DrawUniform {
        let m = &d.material;
        let (kind, pattern_color, scale, amount) = match m.pattern {
            Pattern::Solid => (0, m.color, 0.0, 0.0),
            Pattern::Checker { color, scale } => (1, color, scale, 0.0),
            Pattern::Stripes { color, scale } => (2, color, scale, 0.0),
            Pattern::Noise { amount, scale } => (3, m.color, scale, amount),
        };
        DrawUniform {
            model: d.model.to_cols_array_2d(),
            normal: normal_matrix(&d.model).map(|c| c.extend(0.0).to_array()),
            color: [m.color[0], m.color[1], m.color[2], 1.0],
            pattern_color: [pattern_color[0], pattern_color[1], pattern_color[2], 1.0],
            params: [scale, amount, m.specular, m.shininess.max(1.0)],
            kind,
            object_id: d.object_id,
            _pad: [0; 2],
        }
    }
}

/// Columns of the inverse transpose of the model's upper 3x3, up to a positive factor (the shader
/// normalises): for columns a, b, c it is [b x c, c x a, a x b] / det. Keeps normals perpendicular
/// under non-uniform scale.
fn normal_matrix(model: &Mat4) -> [Vec3; 3] {
    let [a, b, c] = [model.x_axis, model.y_axis, model.z_axis].map(|v| v.truncate());
    let sign = a.dot(b.cross(c)).signum();
    [b.cross(c), c.cross(a), a.cross(b)].map(|col| col * sign)
}
