//! The norm-matched random-residual control: a residual of the same per-step norm as the trained
//! one, in a random direction, on the continuous dims only (the last dim, the gripper, is kept
//! from the base), clipped to the action range. It separates "any change of this size" from
//! "the change the calibrator learned".

use crate::action::{ActionChunk, ChunkView};
use crate::calibrator::ResidualCalibrator;
use crate::error::Result;
use rand::{Rng, SeedableRng};

#[derive(Clone, Debug)]
pub struct RandomResidual {
    pub calibrator: ResidualCalibrator,
    /// Clip range of the continuous dims (libero_env: [-1, 1]).
    pub low: f32,
    pub high: f32,
}

impl RandomResidual {
    pub fn new(calibrator: ResidualCalibrator) -> Self {
        Self { calibrator, low: -1.0, high: 1.0 }
    }

    /// `seed` picks the direction (pass a different one per chunk, e.g. from episode and step).
    pub fn calibrate(
        &self,
        base: &ActionChunk,
        z: &[f32],
        residual_scale: f32,
        seed: u64,
    ) -> Result<ActionChunk> {
        let trained = self.calibrator.calibrate(base, z, residual_scale)?;
        Ok(randomize(base, &trained, self.low, self.high, seed))
    }
}

/// Per row t: n_t = ||ref_t[..D-1] - base_t[..D-1]||, out_t[..D-1] = clip(base + n_t u_t),
/// u_t uniform on the unit sphere (normalised Gaussian), out_t[D-1] = base_t[D-1].
pub fn randomize<'a>(
    base: impl Into<ChunkView<'a>>,
    reference: impl Into<ChunkView<'a>>,
    low: f32,
    high: f32,
    seed: u64,
) -> ActionChunk {
    let (base, reference) = (base.into(), reference.into());
    let d = base.dim();
    let cont = d.saturating_sub(1).max(1).min(d);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = base.as_slice().to_vec();
    for t in 0..base.horizon() {
        let b = base.row(t);
        let r = reference.row(t);
        let n =
            b[..cont].iter().zip(&r[..cont]).map(|(x, y)| (y - x) * (y - x)).sum::<f32>().sqrt();
        let mut u: Vec<f32> = (0..cont).map(|_| gaussian(&mut rng)).collect();
        let un = u.iter().map(|v| v * v).sum::<f32>().sqrt().max(f32::MIN_POSITIVE);
        u.iter_mut().for_each(|v| *v /= un);
        for j in 0..cont {
            out[t * d + j] = (b[j] + n * u[j]).clamp(low, high);
        }
    }
    ActionChunk::from_trusted(base.horizon(), d, out)
}

/// Standard normal by Box-Muller.
fn gaussian(rng: &mut impl Rng) -> f32 {
    let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
    let u2: f64 = rng.random();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_norm_keeps_gripper_and_is_seeded() {
        let base = ActionChunk::new(2, 4, vec![0.0, 0.1, 0.2, 1.0, 0.3, 0.2, 0.1, -1.0]).unwrap();
        let reference =
            ActionChunk::new(2, 4, vec![0.1, 0.1, 0.2, 0.0, 0.3, 0.0, 0.1, 0.5]).unwrap();
        let out = randomize(&base, &reference, -1.0, 1.0, 42);
        for (t, n) in [(0, 0.1f32), (1, 0.2)] {
            let got = (0..3).map(|j| (out.row(t)[j] - base.row(t)[j]).powi(2)).sum::<f32>().sqrt();
            assert!((got - n).abs() < 1e-5, "row {t}: {got} vs {n}");
            assert_eq!(out.row(t)[3], base.row(t)[3], "gripper kept from base");
        }
        assert_eq!(out, randomize(&base, &reference, -1.0, 1.0, 42));
        assert_ne!(out, randomize(&base, &reference, -1.0, 1.0, 43));
        assert_ne!(out, reference, "the direction is random, not the trained one");
    }

    #[test]
    fn clips_to_range() {
        let base = ActionChunk::new(1, 3, vec![0.99, -0.99, 1.0]).unwrap();
        let reference = ActionChunk::new(1, 3, vec![0.0, 0.0, 1.0]).unwrap();
        let out = randomize(&base, &reference, -1.0, 1.0, 1);
        assert!(out.as_slice()[..2].iter().all(|v| (-1.0..=1.0).contains(v)));
    }
}
