#![doc = include_str!("../README.md")]
pub mod demos;
pub mod network;
pub mod parallel;
pub mod policy;
pub mod training;
pub mod triplets;

pub use network::{ACTION_DIM, Carrier, CarrierConfig, CarrierError, STATE_DIM};
pub use policy::{
    ActError, Observation, Policy, PolicyChunk, PolicyShape, PolicySource, RemotePolicy,
};
