#![doc = include_str!("../README.md")]
pub mod calibrate;
pub mod calibrator;
pub mod error;
pub mod gate;
pub mod offline;
pub mod probe;

pub use calibrate::{BoxError, Calibrate, ProbeView};
pub use calibrator::{
    CalibrateResult, Calibrator, Instruction, Mode, Request, Trace, VisualFeatures,
};
pub use error::{GateError, Result};
pub use gate::{Gaps, GateConfig, GateFactors, PhaseUnit};
pub use probe::{BackgroundAttenuation, Canonicalize, Probe, ProbeMask};
