//! The random-residual controls: the trained residual's size with a random direction, on the
//! continuous dims only (the last dim is the gripper), clipped to the action range. They separate
//! "any change of this size" from "the change the calibrator learned".
//!
//! - `rotate` (the `random` arm): the core's own residual vector r_t = a_br_t - a0_t turned by one
//!   random orthogonal matrix Q per episode, a0_t + Q r_t: the same norm, the same time course and
//!   the same gripper share as the core's, only its direction in the continuous dims is random.
//! - `randomize` (the `random_per_row` arm, the earlier control): per row a fresh random unit
//!   direction scaled to that row's residual norm, the gripper kept from the base. Redrawing every
//!   row of every chunk makes it noise, which stops most behaviour whatever its direction.

use crate::action::{ActionChunk, ChunkView};
use rand::{Rng, SeedableRng};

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

/// A Haar-random `n x n` orthogonal matrix (row-major) from `seed`: Gram-Schmidt on Gaussian
/// vectors, which is QR with a positive diagonal of R (Mezzadri 2007).
pub fn random_orthogonal(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut q = vec![0f64; n * n];
    let mut i = 0;
    while i < n {
        let mut v: Vec<f64> = (0..n).map(|_| f64::from(gaussian(&mut rng))).collect();
        for j in 0..i {
            let dot: f64 = (0..n).map(|k| v[k] * q[j * n + k]).sum();
            (0..n).for_each(|k| v[k] -= dot * q[j * n + k]);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        // A draw (numerically) inside the span of the rows so far is drawn again.
        if norm > 1e-6 {
            (0..n).for_each(|k| q[i * n + k] = v[k] / norm);
            i += 1;
        }
    }
    q.into_iter().map(|x| x as f32).collect()
}

/// Per row t: out_t[..D-1] = clip(base_t + Q (ref_t - base_t)) on the continuous dims with
/// `q` = `random_orthogonal(D-1, seed)` (one Q for every row: pass the same seed for every chunk
/// of an episode), out_t[D-1] = ref_t[D-1] (the gripper's residual as the reference has it).
pub fn rotate<'a>(
    base: impl Into<ChunkView<'a>>,
    reference: impl Into<ChunkView<'a>>,
    low: f32,
    high: f32,
    seed: u64,
) -> ActionChunk {
    let (base, reference) = (base.into(), reference.into());
    let d = base.dim();
    let cont = d.saturating_sub(1).max(1).min(d);
    let q = random_orthogonal(cont, seed);
    let mut out = reference.as_slice().to_vec();
    for t in 0..base.horizon() {
        let (b, r) = (base.row(t), reference.row(t));
        for i in 0..cont {
            let turned: f32 = (0..cont).map(|k| q[i * cont + k] * (r[k] - b[k])).sum();
            out[t * d + i] = (b[i] + turned).clamp(low, high);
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
    fn rotation_keeps_each_rows_norm_the_gripper_residual_and_one_q_per_seed() {
        let base = ActionChunk::new(
            3,
            4,
            vec![0.0, 0.1, 0.2, -1.0, 0.1, 0.1, 0.1, -1.0, 0.2, 0.0, 0.0, -1.0],
        )
        .unwrap();
        let reference = ActionChunk::new(
            3,
            4,
            vec![0.1, 0.1, 0.2, 1.0, 0.1, 0.3, 0.1, 1.0, 0.2, 0.0, 0.05, -1.0],
        )
        .unwrap();
        let out = rotate(&base, &reference, -1.0, 1.0, 9);
        let q = random_orthogonal(3, 9);
        for t in 0..3 {
            let (b, r, o) = (base.row(t), reference.row(t), out.row(t));
            let n = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
            let res: Vec<f32> = (0..3).map(|j| r[j] - b[j]).collect();
            let got: Vec<f32> = (0..3).map(|j| o[j] - b[j]).collect();
            assert!((n(&got) - n(&res)).abs() < 1e-6, "row {t}: the core's norm");
            assert_eq!(o[3], r[3], "row {t}: the gripper as the core has it");
            // The same Q on every row: out - base = Q (ref - base).
            for i in 0..3 {
                let want: f32 = (0..3).map(|k| q[i * 3 + k] * res[k]).sum();
                assert!((got[i] - want).abs() < 1e-6);
            }
        }
        assert_ne!(out, reference, "a random direction, not the core's");
        assert_eq!(out, rotate(&base, &reference, -1.0, 1.0, 9));
        assert_ne!(out, rotate(&base, &reference, -1.0, 1.0, 10));
        // Q is orthogonal: Q Q^T = I.
        let q = random_orthogonal(6, 3);
        for i in 0..6 {
            for j in 0..6 {
                let dot: f32 = (0..6).map(|k| q[i * 6 + k] * q[j * 6 + k]).sum();
                assert!((dot - f32::from(u8::from(i == j))).abs() < 1e-5, "({i}, {j}): {dot}");
            }
        }
    }

    #[test]
    fn clips_to_range() {
        let base = ActionChunk::new(1, 3, vec![0.99, -0.99, 1.0]).unwrap();
        let reference = ActionChunk::new(1, 3, vec![0.0, 0.0, 1.0]).unwrap();
        let out = randomize(&base, &reference, -1.0, 1.0, 1);
        assert!(out.as_slice()[..2].iter().all(|v| (-1.0..=1.0).contains(v)));
    }
}
