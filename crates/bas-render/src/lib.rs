#![doc = include_str!("../README.md")]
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
