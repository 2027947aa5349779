#![doc = include_str!("../README.md")]
pub mod bench;
pub mod cadence;
pub mod client;
pub mod config;
pub mod doorbell;
pub mod error;
pub mod handler;
pub mod ipc;
pub mod msgpack_numpy;
pub mod openpi;
pub mod process;
pub mod proxy;
pub mod server;
pub mod stats;
pub mod websocket;
pub mod wire;

pub use client::{Calibrated, Client, ClientOptions, ProbeMaskArg};
pub use error::{Result, ServiceError};
pub use handler::{Handler, ServerInfo};
pub use server::{Control, Server, ServerConfig, WaitStrategy};
