#![doc = include_str!("../README.md")]
pub mod catalog;
pub mod emulated;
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
