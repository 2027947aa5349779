//! bas-sim: LIBERO-style tabletop tasks with the PiPER arm. Rapier physics (Z-up, metres, dt 1/240),
//! the arm from the project's URDF, wgpu offscreen rendering on the CPU (RGB, object-id mask,
//! depth), tasks from TOML, the paper's interventions, a scripted expert, and MCAP recording.

pub mod campaign;
pub mod carrier;
pub mod catalog;
pub mod episode;
pub mod expert;
pub mod image;
pub mod intervention;
pub mod kinematics;
pub mod physics;
pub mod record;
pub mod rollout;
pub mod render;
pub mod scene;
pub mod task;
pub mod view;
