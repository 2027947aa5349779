//! bas-service: the calibration service. The wire protocol shared by server and clients, the
//! iceoryx2 request/response server loop and the Rust client, and the WebSocket + msgpack-numpy
//! transport that serves the same calibration the way OpenPI serves policies (the baseline).
//! Knows bas-core and bas-gate only through `Calibrator`.

pub mod bench;
pub mod client;
pub mod config;
pub mod error;
pub mod handler;
pub mod ipc;
pub mod msgpack_numpy;
pub mod process;
pub mod proxy;
pub mod server;
pub mod stats;
pub mod websocket;
pub mod wire;

pub use client::{CalibrateCall, Calibrated, Client, ClientOptions, ProbeMaskArg};
pub use error::{Result, ServiceError};
pub use handler::{Handler, ServerInfo};
pub use server::{Control, Server, ServerConfig, WaitStrategy};
