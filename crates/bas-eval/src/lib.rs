#![doc = include_str!("../README.md")]
pub mod campaign;
pub mod carrier;
pub mod plots;
pub mod report;
pub mod rollout;
pub mod runner;
pub mod training;
