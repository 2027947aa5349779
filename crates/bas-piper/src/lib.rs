#![doc = include_str!("../README.md")]
pub mod bus;
pub mod codec;
pub mod driver;
pub mod ee;
pub mod emulator;
pub mod executor;
pub mod frame;
pub mod kinematics;
pub mod model;
pub mod plan;
pub mod record;
pub mod run;

pub use codec::{Codec, CodecError, FirmwareProfile, Message};
pub use frame::CanFrame;
