#![doc = include_str!("../README.md")]
pub mod action;
pub mod checkpoint;
pub mod diagnostics;
pub mod error;
pub mod features;
pub mod mlp;
pub mod objective;
pub mod random_residual;
pub mod records;
pub mod residual;
pub mod synth;
pub mod train;

pub use action::{ActionChunk, ChunkView, Layout};
pub use checkpoint::Checkpoint;
pub use error::{CoreError, Result};
pub use features::{CachedEncoder, EncoderSpec, InstructionEncoder, InstructionFeatures};
pub use residual::ResidualCalibrator;
