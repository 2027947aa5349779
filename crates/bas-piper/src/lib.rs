//! bas-piper: the AgileX PiPER arm over CAN. Its model (the project's URDF), the typed frame codec
//! (every frame of the PiPER sheet, both directions), transports behind `CanBus` (SocketCAN for a
//! real can0, and a cross-process virtual bus), an emulator, the driver with its safety layer, the
//! chunk executor, runs of checked plans (`bas piper run`), and MCAP recording of them.

pub mod bus;
pub mod codec;
pub mod driver;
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
