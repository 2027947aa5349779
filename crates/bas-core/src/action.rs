//! Action chunks `a_t^(0)` [H x D] and the two calibration layouts of the reference.

use crate::error::{CoreError, Result};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// An action chunk of `horizon` steps x `dim` action dims, f32, row-major.
/// Always finite and exactly `horizon * dim` long (checked at construction).
#[derive(Clone, Debug, PartialEq)]
pub struct ActionChunk {
    horizon: usize,
    dim: usize,
    data: Vec<f32>,
}

impl ActionChunk {
    /// A chunk from row-major values; rejects a wrong length or any non-finite value.
    pub fn new(horizon: usize, dim: usize, data: Vec<f32>) -> Result<Self> {
        if horizon == 0 || dim == 0 {
            return Err(CoreError::Config(format!(
                "action chunk shape {horizon} x {dim}: both sides must be >= 1"
            )));
        }
        check_len("action chunk", horizon * dim, data.len())?;
        check_finite("action chunk", &data)?;
        Ok(Self { horizon, dim, data })
    }

    /// A single action (H = 1).
    pub fn single(data: Vec<f32>) -> Result<Self> {
        let d = data.len();
        Self::new(1, d, data)
    }

    pub fn from_rows(rows: &[Vec<f32>]) -> Result<Self> {
        let h = rows.len();
        let d = rows.first().map_or(0, Vec::len);
        let mut data = Vec::with_capacity(h * d);
        for (i, r) in rows.iter().enumerate() {
            if r.len() != d {
                return Err(CoreError::Dimension {
                    what: format!("row {i} of the action chunk"),
                    expected: d,
                    got: r.len(),
                });
            }
            data.extend_from_slice(r);
        }
        Self::new(h, d, data)
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }
    pub fn dim(&self) -> usize {
        self.dim
    }
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }
    pub fn row(&self, t: usize) -> &[f32] {
        &self.data[t * self.dim..(t + 1) * self.dim]
    }

    /// The chunk borrowed, as a request carries it.
    pub fn view(&self) -> ChunkView<'_> {
        ChunkView { horizon: self.horizon, dim: self.dim, data: &self.data }
    }

    /// Built by code that already guarantees the invariants (calibrator outputs).
    pub(crate) fn from_trusted(horizon: usize, dim: usize, data: Vec<f32>) -> Self {
        debug_assert_eq!(data.len(), horizon * dim);
        Self { horizon, dim, data }
    }
}

impl<'a> From<&'a ActionChunk> for ChunkView<'a> {
    fn from(c: &'a ActionChunk) -> Self {
        c.view()
    }
}

/// An action chunk borrowed from memory the caller owns (a request read in place from shared
/// memory, a numpy buffer): the same invariants as [`ActionChunk`], checked at construction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChunkView<'a> {
    horizon: usize,
    dim: usize,
    data: &'a [f32],
}

impl<'a> ChunkView<'a> {
    /// A view of row-major values; rejects a wrong length or any non-finite value.
    pub fn new(horizon: usize, dim: usize, data: &'a [f32]) -> Result<Self> {
        if horizon == 0 || dim == 0 {
            return Err(CoreError::Config(format!(
                "action chunk shape {horizon} x {dim}: both sides must be >= 1"
            )));
        }
        check_len("action chunk", horizon.saturating_mul(dim), data.len())?;
        check_finite("action chunk", data)?;
        Ok(Self { horizon, dim, data })
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }
    pub fn dim(&self) -> usize {
        self.dim
    }
    pub fn as_slice(&self) -> &'a [f32] {
        self.data
    }
    pub fn row(&self, t: usize) -> &'a [f32] {
        &self.data[t * self.dim..(t + 1) * self.dim]
    }
    pub fn to_chunk(&self) -> ActionChunk {
        ActionChunk { horizon: self.horizon, dim: self.dim, data: self.data.to_vec() }
    }
}

/// How a chunk is fed to the residual MLP.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// Each row of the H x D chunk is calibrated separately with the same z (in = D + |z|, out = D).
    PerStep,
    /// The whole chunk is one vector (in = H*D + |z|, out = H*D).
    FlattenedChunk,
}

impl Layout {
    pub fn as_str(self) -> &'static str {
        match self {
            Layout::PerStep => "per_step",
            Layout::FlattenedChunk => "flattened_chunk",
        }
    }
}

impl fmt::Display for Layout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Layout {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "per_step" => Ok(Layout::PerStep),
            "flattened_chunk" => Ok(Layout::FlattenedChunk),
            _ => Err(CoreError::Unknown {
                kind: "layout",
                got: s.to_string(),
                expected: "per_step, flattened_chunk".into(),
            }),
        }
    }
}

pub(crate) fn check_len(what: &str, expected: usize, got: usize) -> Result<()> {
    if expected != got {
        return Err(CoreError::Dimension { what: what.to_string(), expected, got });
    }
    Ok(())
}

pub(crate) fn check_finite(what: &str, xs: &[f32]) -> Result<()> {
    match xs.iter().position(|x| !x.is_finite()) {
        Some(index) => {
            Err(CoreError::NonFinite { what: what.to_string(), index, value: xs[index] })
        }
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_wrong_length_and_non_finite() {
        let e = ActionChunk::new(2, 3, vec![0.0; 5]).unwrap_err().to_string();
        assert!(e.contains("expected 6") && e.contains("5 values"), "{e}");
        let e = ActionChunk::new(1, 2, vec![0.0, f32::NAN]).unwrap_err().to_string();
        assert!(e.contains("value 1 is NaN"), "{e}");
        assert!(ActionChunk::new(1, 2, vec![0.0, f32::INFINITY]).is_err());
        assert!(ActionChunk::new(0, 2, vec![]).is_err());
    }

    #[test]
    fn a_view_has_the_chunks_invariants() {
        let c = ActionChunk::new(2, 2, vec![1.0, 2.0, 3.0, 4.0]).unwrap();
        let v = c.view();
        assert_eq!((v.horizon(), v.dim(), v.row(1)), (2, 2, &[3.0, 4.0][..]));
        assert_eq!(v.to_chunk(), c);
        let e = ChunkView::new(2, 3, &[0.0; 5]).unwrap_err().to_string();
        assert!(e.contains("expected 6") && e.contains("5 values"), "{e}");
        assert!(ChunkView::new(1, 2, &[0.0, f32::NAN]).unwrap_err().to_string().contains("NaN"));
        assert!(ChunkView::new(0, 2, &[]).is_err());
        // A shape whose product overflows is refused, not wrapped around to a small length.
        assert!(ChunkView::new(usize::MAX, 2, &[0.0; 2]).is_err());
    }

    #[test]
    fn rows_are_row_major() {
        let c = ActionChunk::from_rows(&[vec![1.0, 2.0], vec![3.0, 4.0]]).unwrap();
        assert_eq!(c.row(1), &[3.0, 4.0]);
        assert_eq!(c.as_slice(), &[1.0, 2.0, 3.0, 4.0]);
        assert!(ActionChunk::from_rows(&[vec![1.0, 2.0], vec![3.0]]).is_err());
    }

    #[test]
    fn layout_names_round_trip() {
        for l in [Layout::PerStep, Layout::FlattenedChunk] {
            assert_eq!(l.as_str().parse::<Layout>().unwrap(), l);
        }
        assert!(
            "rows".parse::<Layout>().unwrap_err().to_string().contains("per_step, flattened_chunk")
        );
    }
}
