//! One interface for everything that calibrates a chunk: the `Calibrator` in this process, or a
//! client of `bas serve` (bas-service implements it for its `Client`). The evaluation's rollouts
//! take a `&mut dyn Calibrate` and do not care where the work happens; `bas piper run` wraps one
//! in the chunk runner's `bas_piper::run::ChunkCalibration` (bas-piper does not depend on this
//! crate).

use crate::calibrator::{CalibrateResult, Calibrator, Request};
use crate::error::GateError;
use crate::probe::{BackgroundAttenuation, Probe, ProbeMask};

/// The error of a calibration, whichever side it came from (its source chain kept).
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Which probe view phi_sty (Eq. 5): the project's canonicaliser or the reference's background
/// attenuation, each with its default settings (what the service offers).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProbeView {
    #[default]
    Canonical,
    Reference,
}

impl std::str::FromStr for ProbeView {
    type Err = GateError;
    fn from_str(s: &str) -> Result<Self, GateError> {
        match s {
            "canonical" => Ok(Self::Canonical),
            "reference" => Ok(Self::Reference),
            _ => Err(GateError::Config(format!(
                "probe view `{s}`: expected reference (the paper's background attenuation) or canonical"
            ))),
        }
    }
}

impl ProbeView {
    pub fn attenuation(self) -> BackgroundAttenuation {
        match self {
            ProbeView::Canonical => BackgroundAttenuation::default(),
            ProbeView::Reference => BackgroundAttenuation::reference(),
        }
    }
}

pub trait Calibrate {
    /// The calibrated chunk and its trace for one request.
    fn calibrate(&mut self, req: &Request<'_>) -> Result<CalibrateResult, BoxError>;
    /// The probe view of an RGB u8 image (`width` x `height` x 3) under `mask`.
    fn probe(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
        mask: ProbeMask<'_>,
        view: ProbeView,
    ) -> Result<Vec<u8>, BoxError>;
}

impl Calibrate for Calibrator {
    fn calibrate(&mut self, req: &Request<'_>) -> Result<CalibrateResult, BoxError> {
        Ok(Calibrator::calibrate(self, req)?)
    }

    fn probe(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
        mask: ProbeMask<'_>,
        view: ProbeView,
    ) -> Result<Vec<u8>, BoxError> {
        Ok(Probe::new(view.attenuation()).apply(rgb, width, height, mask)?)
    }
}
