//! bas-sim: LIBERO-style tabletop tasks with the PiPER arm. Rapier physics (Z-up, metres, dt 1/240),
//! the arm from the project's URDF, views rendered by bas-render (RGB, object-id mask, depth),
//! tasks from TOML, the paper's interventions, a scripted expert, and MCAP recording. No method
//! and no ML: the evaluation lives in bas-eval.

pub mod catalog;
pub mod episode;
mod error;
pub mod expert;
pub mod intervention;
pub mod physics;
pub mod record;
pub mod scene;
pub mod snapshot;
pub mod task;
pub mod view;

pub use error::SimError;
