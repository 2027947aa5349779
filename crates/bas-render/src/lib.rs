//! bas-render: a headless wgpu renderer. One pass draws a list of meshes into RGB, an object-id
//! mask and metric depth, then reads all three back. Built for a CPU rasteriser (Vulkan lavapipe,
//! or GL llvmpipe with `WGPU_BACKEND=gl`): meshes are uploaded once, and every per-frame GPU
//! resource (targets, uniform slots, readback buffer) is kept and reused, so a frame costs one
//! submit and one map. PNG output and small image helpers are in [`image`].
//!
//! Conventions: right-handed world, usually Z-up, metres. Transforms are glam's column-major
//! `Mat4`. Colours are linear 0..1; the RGB output is sRGB-encoded 8-bit.

mod camera;
mod draw;
mod error;
mod frame;
pub mod image;
mod mesh;
mod renderer;
mod uniforms;

pub use camera::{Camera, Lighting};
pub use draw::{Draw, Material, Pattern};
pub use error::RenderError;
pub use frame::Frame;
pub use glam::Mat4;
pub use mesh::{Mesh, MeshId};
pub use renderer::Renderer;

#[cfg(test)]
mod tests;
