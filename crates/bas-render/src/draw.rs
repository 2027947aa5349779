//! What a frame draws: mesh instances with a world transform, a material and an object id.

use crate::MeshId;
use glam::Mat4;

/// Procedural surface pattern, evaluated per fragment. `scale` is cells (or stripes) per metre of
/// the mesh's uv surface coordinates; noise uses object-space position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    Solid,
    /// Checkerboard of the material colour and `color`.
    Checker {
        color: [f32; 3],
        scale: f32,
    },
    /// Bands across the u direction alternating the material colour and `color`.
    Stripes {
        color: [f32; 3],
        scale: f32,
    },
    /// Smooth value noise modulating the material colour by up to +-`amount` (relative).
    Noise {
        amount: f32,
        scale: f32,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Linear 0..1 base colour.
    pub color: [f32; 3],
    pub pattern: Pattern,
    /// Weight of the white Blinn-Phong highlight (0 = matte).
    pub specular: f32,
    /// Blinn-Phong exponent; values below 1 are treated as 1.
    pub shininess: f32,
}

impl Material {
    /// A plain, slightly glossy material of one colour.
    pub fn solid(color: [f32; 3]) -> Material {
        Material { color, pattern: Pattern::Solid, specular: 0.2, shininess: 32.0 }
    }
}

impl Default for Material {
    fn default() -> Material {
        Material::solid([0.6, 0.6, 0.6])
    }
}

/// One mesh instance in a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Draw {
    pub mesh: MeshId,
    /// World-from-object transform, column-major. Rigid or positively scaled (a mirroring transform
    /// flips the winding and the faces get culled).
    pub model: Mat4,
    pub material: Material,
    /// Written to the mask; 0 means background.
    pub object_id: u32,
}
