//! bas-gate: the preserving auxiliary of BAS-VLA. The probe view phi_sty, the four gate factors,
//! weak fusion, and the deployment modes composed into one `Calibrator` with per-chunk traces.

pub mod calibrate;
pub mod calibrator;
pub mod error;
pub mod gate;
pub mod probe;
pub mod records;

pub use calibrate::{BoxError, Calibrate, ProbeView};
pub use calibrator::{
    CalibrateResult, Calibrator, Instruction, Mode, Request, Trace, VisualFeatures,
};
pub use error::{GateError, Result};
pub use gate::{Gaps, GateConfig, GateFactors, PhaseUnit};
pub use probe::{BackgroundAttenuation, Canonicalize, Probe, ProbeMask};
