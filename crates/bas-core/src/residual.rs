//! The residual calibrator r_theta and the breaking-centered core output
//! a_br = a0 + lambda * (cal(a0, z) - a0), cal = a0 + delta_scale * tanh(mlp([a0, z]))   (Eq. 1)

use crate::action::{ActionChunk, ChunkView, Layout, check_finite, check_len};
use crate::error::{CoreError, Result};
use crate::mlp::{Mlp, MlpShape, tanh};
use faer::{Accum, MatMut, MatRef, Par};
use rand::SeedableRng;

pub const DEFAULT_HIDDEN: usize = 64;
pub const DEFAULT_DELTA_SCALE: f32 = 0.35;

#[derive(Clone, Debug, PartialEq)]
pub struct ResidualCalibrator {
    layout: Layout,
    /// Width of one MLP row: D for per_step, H*D for flattened_chunk.
    action_dim: usize,
    feature_dim: usize,
    delta_scale: f32,
    mlp: Mlp<f32>,
    /// The weights transposed ([in x out] row-major): the layout faer multiplies fastest when
    /// activations are row-major. Serving reads only these.
    packed: Packed,
}

#[derive(Clone, Debug, PartialEq)]
struct Packed {
    w1a_t: Vec<f32>,
    w1z_t: Vec<f32>,
    b1: Vec<f32>,
    w2_t: Vec<f32>,
    b2: Vec<f32>,
    w3_t: Vec<f32>,
    b3: Vec<f32>,
}

/// [rows x cols] row-major -> its transpose, optionally only columns `c0..c1`.
fn transpose(w: &[f32], rows: usize, cols: usize, c0: usize, c1: usize) -> Vec<f32> {
    let mut t = Vec::with_capacity((c1 - c0) * rows);
    for c in c0..c1 {
        t.extend((0..rows).map(|r| w[r * cols + c]));
    }
    t
}

impl Packed {
    fn new(mlp: &Mlp<f32>, action_dim: usize) -> Self {
        let s = mlp.shape();
        let [w1, b1, w2, b2, w3, b3] = mlp.layers();
        Self {
            w1a_t: transpose(w1, s.hidden, s.input, 0, action_dim),
            w1z_t: transpose(w1, s.hidden, s.input, action_dim, s.input),
            b1: b1.to_vec(),
            w2_t: transpose(w2, s.hidden, s.hidden, 0, s.hidden),
            b2: b2.to_vec(),
            w3_t: transpose(w3, s.output, s.hidden, 0, s.hidden),
            b3: b3.to_vec(),
        }
    }
}

/// y[n x o] (+)= x[n x i] wt[i x o], all row-major.
fn matmul_acc(y: &mut [f32], x: &[f32], wt: &[f32], n: usize, i: usize, o: usize) {
    faer::linalg::matmul::matmul(
        MatMut::from_row_major_slice_mut(y, n, o),
        Accum::Add,
        MatRef::from_row_major_slice(x, n, i),
        MatRef::from_row_major_slice(wt, i, o),
        1.0f32,
        Par::Seq,
    );
    clear_upper_state();
}

/// faer's AVX-512/AVX2 kernels return with the upper halves of the vector registers dirty; on
/// Intel cores every SSE-encoded instruction after that (our baseline-x86-64 ReLU, tanh and
/// copies) pays a state-transition penalty, which made a 10 x 7 forward 4-6x slower. AMD Zen has
/// no such penalty; vzeroupper costs about a cycle either way.
#[inline]
fn clear_upper_state() {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx")]
        fn zero_upper() {
            std::arch::x86_64::_mm256_zeroupper()
        }
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU supports AVX, the only requirement of vzeroupper.
            unsafe { zero_upper() }
        }
    }
}

fn fill_rows(y: &mut [f32], bias: &[f32]) {
    for row in y.chunks_exact_mut(bias.len()) {
        row.copy_from_slice(bias);
    }
}

impl ResidualCalibrator {
    /// A fresh calibrator: the exact identity (last layer zero), first layers seeded.
    pub fn new_identity(
        layout: Layout,
        action_dim: usize,
        feature_dim: usize,
        hidden: usize,
        delta_scale: f32,
        seed: u64,
    ) -> Result<Self> {
        let shape = MlpShape { input: action_dim + feature_dim, hidden, output: action_dim };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        Self::from_mlp(
            layout,
            action_dim,
            feature_dim,
            delta_scale,
            Mlp::new_identity(shape, &mut rng),
        )
    }

    pub fn from_mlp(
        layout: Layout,
        action_dim: usize,
        feature_dim: usize,
        delta_scale: f32,
        mlp: Mlp<f32>,
    ) -> Result<Self> {
        let s = mlp.shape();
        if action_dim == 0 || s.hidden == 0 {
            return Err(CoreError::Config(format!(
                "calibrator needs action_dim >= 1 and hidden >= 1, got {action_dim} and {}",
                s.hidden
            )));
        }
        if s.input != action_dim + feature_dim || s.output != action_dim {
            return Err(CoreError::Config(format!(
                "network shape {} -> {} does not fit action_dim {action_dim} + feature_dim {feature_dim}",
                s.input, s.output
            )));
        }
        if !(delta_scale.is_finite() && delta_scale > 0.0) {
            return Err(CoreError::Config(format!(
                "delta_scale {delta_scale}: expected a finite number > 0"
            )));
        }
        if let Some(i) = mlp.params().iter().position(|v| !v.is_finite()) {
            return Err(CoreError::Config(format!("calibrator weight {i} is not finite")));
        }
        let packed = Packed::new(&mlp, action_dim);
        Ok(Self { layout, action_dim, feature_dim, delta_scale, mlp, packed })
    }

    pub fn layout(&self) -> Layout {
        self.layout
    }
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    pub fn feature_dim(&self) -> usize {
        self.feature_dim
    }
    pub fn hidden(&self) -> usize {
        self.mlp.shape().hidden
    }
    pub fn delta_scale(&self) -> f32 {
        self.delta_scale
    }
    pub fn mlp(&self) -> &Mlp<f32> {
        &self.mlp
    }

    /// Checks a chunk against the layout: per_step needs D == action_dim, flattened_chunk needs
    /// H*D == action_dim. Nothing is padded or truncated.
    pub fn check_chunk<'a>(&self, base: impl Into<ChunkView<'a>>) -> Result<()> {
        let base = base.into();
        match self.layout {
            Layout::PerStep if base.dim() != self.action_dim => Err(CoreError::Dimension {
                what: format!(
                    "each step of the {}x{} chunk (per_step layout)",
                    base.horizon(),
                    base.dim()
                ),
                expected: self.action_dim,
                got: base.dim(),
            }),
            Layout::FlattenedChunk if base.as_slice().len() != self.action_dim => {
                Err(CoreError::Dimension {
                    what: format!(
                        "the flattened {}x{} chunk (flattened_chunk layout)",
                        base.horizon(),
                        base.dim()
                    ),
                    expected: self.action_dim,
                    got: base.as_slice().len(),
                })
            }
            _ => Ok(()),
        }
    }

    fn check_features(&self, z: &[f32]) -> Result<()> {
        if z.len() != self.feature_dim {
            return Err(CoreError::FeatureDim {
                encoder: "checkpoint".into(),
                expected: self.feature_dim,
                got: z.len(),
            });
        }
        check_finite("instruction features", z)
    }

    /// Eq. 1 for one chunk.
    pub fn calibrate(
        &self,
        base: &ActionChunk,
        z: &[f32],
        residual_scale: f32,
    ) -> Result<ActionChunk> {
        self.check_chunk(base)?;
        let mut out = vec![0f32; base.as_slice().len()];
        self.calibrate_many(base.as_slice(), z, 1, residual_scale, &mut out)?;
        Ok(ActionChunk::from_trusted(base.horizon(), base.dim(), out))
    }

    /// Eq. 1 for one chunk (`base`, H x D row-major, checked against the layout) into `out`, of the
    /// same length. Allocates nothing once this thread has served a chunk of this size: the
    /// activations live in a per-thread scratch that only grows.
    pub fn calibrate_into(
        &self,
        base: &[f32],
        z: &[f32],
        residual_scale: f32,
        out: &mut [f32],
    ) -> Result<()> {
        self.check_flat(base)?;
        check_finite("action", base)?;
        check_len("output slots (one per action value)", base.len(), out.len())?;
        self.calibrate_many(base, z, 1, residual_scale, out)
    }

    /// Eq. 1 for a batch of chunks, each with its own instruction features.
    pub fn calibrate_batch(
        &self,
        bases: &[ActionChunk],
        zs: &[&[f32]],
        residual_scale: f32,
    ) -> Result<Vec<ActionChunk>> {
        check_len("feature vectors in the batch (one per chunk)", bases.len(), zs.len())?;
        let Some(first) = bases.first() else { return Ok(Vec::new()) };
        let mut flat = Vec::with_capacity(bases.len() * first.as_slice().len());
        let mut zflat = Vec::with_capacity(bases.len() * self.feature_dim);
        for (b, z) in bases.iter().zip(zs) {
            self.check_chunk(b)?;
            if (b.horizon(), b.dim()) != (first.horizon(), first.dim()) {
                return Err(CoreError::Config(format!(
                    "batched chunks must share one shape: {}x{} and {}x{}",
                    first.horizon(),
                    first.dim(),
                    b.horizon(),
                    b.dim()
                )));
            }
            self.check_features(z)?;
            flat.extend_from_slice(b.as_slice());
            zflat.extend_from_slice(z);
        }
        let mut out = vec![0f32; flat.len()];
        self.calibrate_many(&flat, &zflat, bases.len(), residual_scale, &mut out)?;
        let n = first.as_slice().len();
        Ok(out
            .chunks_exact(n)
            .map(|c| ActionChunk::from_trusted(first.horizon(), first.dim(), c.to_vec()))
            .collect())
    }

    /// A flat action vector as the triplet records hold it (length a multiple of action_dim for
    /// per_step, exactly action_dim for flattened_chunk).
    pub fn calibrate_flat(&self, base: &[f32], z: &[f32], residual_scale: f32) -> Result<Vec<f32>> {
        let mut out = vec![0f32; base.len()];
        self.calibrate_into(base, z, residual_scale, &mut out)?;
        Ok(out)
    }

    fn check_flat(&self, base: &[f32]) -> Result<()> {
        if base.is_empty()
            || !base.len().is_multiple_of(self.action_dim)
            || (self.layout == Layout::FlattenedChunk && base.len() != self.action_dim)
        {
            return Err(CoreError::Dimension {
                what: format!("flat action ({} layout, a multiple of the row width)", self.layout),
                expected: self.action_dim,
                got: base.len(),
            });
        }
        Ok(())
    }

    /// `groups` chunks (concatenated in `base`), features concatenated in `zs`, into `out`.
    fn calibrate_many(
        &self,
        base: &[f32],
        zs: &[f32],
        groups: usize,
        residual_scale: f32,
        out: &mut [f32],
    ) -> Result<()> {
        if !(residual_scale.is_finite() && residual_scale >= 0.0) {
            return Err(CoreError::Config(format!(
                "residual_scale {residual_scale}: expected a finite number >= 0"
            )));
        }
        if groups == 1 {
            self.check_features(zs)?;
        }
        // out = tanh(mlp([a, z])), then a + delta_scale * out in place.
        SCRATCH.with_borrow_mut(|scratch| self.residual_tanh(base, zs, groups, scratch, out));
        let d = self.delta_scale;
        for (o, &a) in out.iter_mut().zip(base) {
            *o = if residual_scale == 1.0 {
                a + d * *o
            } else {
                // The reference's a + s * (cal - a), rounded the same way.
                a + residual_scale * ((a + d * *o) - a)
            };
        }
        if let Some(i) = out.iter().position(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "calibrated action".into(),
                index: i,
                value: out[i],
            });
        }
        Ok(())
    }
}

/// The serving forward's activations, per thread, grown to the largest chunk served so far.
#[derive(Default)]
struct Scratch {
    zb: Vec<f32>,
    h1: Vec<f32>,
    h2: Vec<f32>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// `v` resized to `n` (allocating only when it grows), for values that are overwritten.
fn slots(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    v.resize(n, 0.0);
    &mut v[..n]
}

impl ResidualCalibrator {
    /// tanh(mlp([a, z])) for every row, into `out`. The feature part of the first layer,
    /// W1[:, D..] z + b1, is computed once per chunk and shared by its rows.
    fn residual_tanh(
        &self,
        base: &[f32],
        zs: &[f32],
        groups: usize,
        scratch: &mut Scratch,
        out: &mut [f32],
    ) {
        let p = &self.packed;
        let (d, h, o) = (self.action_dim, self.hidden(), self.action_dim);
        let rows = base.len() / d;
        let per_group = rows / groups;
        let zb = slots(&mut scratch.zb, groups * h);
        fill_rows(zb, &p.b1);
        if self.feature_dim > 0 {
            matmul_acc(zb, zs, &p.w1z_t, groups, self.feature_dim, h);
        }
        let h1 = slots(&mut scratch.h1, rows * h);
        for (r, row) in h1.chunks_exact_mut(h).enumerate() {
            let g = r / per_group;
            row.copy_from_slice(&zb[g * h..(g + 1) * h]);
        }
        matmul_acc(h1, base, &p.w1a_t, rows, d, h);
        h1.iter_mut().for_each(|v| *v = v.max(0.0));
        let h2 = slots(&mut scratch.h2, rows * h);
        fill_rows(h2, &p.b2);
        matmul_acc(h2, h1, &p.w2_t, rows, h, h);
        h2.iter_mut().for_each(|v| *v = v.max(0.0));
        fill_rows(out, &p.b3);
        matmul_acc(out, h2, &p.w3_t, rows, h, o);
        out.iter_mut().for_each(|v| *v = tanh(*v));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_calibrator(
        layout: Layout,
        action_dim: usize,
        feature_dim: usize,
    ) -> ResidualCalibrator {
        let shape = MlpShape { input: action_dim + feature_dim, hidden: 16, output: action_dim };
        let params = (0..shape.num_params()).map(|i| ((i as f32) * 0.7311).sin() * 0.3).collect();
        ResidualCalibrator::from_mlp(
            layout,
            action_dim,
            feature_dim,
            0.35,
            Mlp::from_params(shape, params).unwrap(),
        )
        .unwrap()
    }

    #[test]
    fn serving_forward_equals_training_forward() {
        // The packed serving path and the training network compute the same function.
        let c = random_calibrator(Layout::PerStep, 3, 2);
        let a = [0.1f32, 0.2, 0.3, -0.4, 0.5, 0.0];
        let z = [1.0f32, 0.5];
        let x: Vec<f32> =
            a.chunks(3).flat_map(|r| r.iter().chain(&z).copied().collect::<Vec<_>>()).collect();
        let want = c.mlp().forward(&x, 2).out;
        let mut got = vec![0f32; 6];
        c.residual_tanh(&a, &z, 1, &mut Scratch::default(), &mut got);
        close(&got, &want);
    }

    /// Different batch sizes take different SIMD kernels: equal up to f32 rounding.
    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= 1e-6, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn fresh_calibrator_is_identity() {
        let c = ResidualCalibrator::new_identity(Layout::PerStep, 7, 4, 64, 0.35, 1).unwrap();
        let base = ActionChunk::new(10, 7, (0..70).map(|i| i as f32 * 0.01).collect()).unwrap();
        assert_eq!(c.calibrate(&base, &[1.0, 0.0, 1.0, 0.0], 1.0).unwrap(), base);
    }

    #[test]
    fn per_step_rows_are_independent_and_batch_matches_single() {
        let c = random_calibrator(Layout::PerStep, 3, 2);
        let a = ActionChunk::new(2, 3, vec![0.1, 0.2, 0.3, -0.4, 0.5, 0.0]).unwrap();
        let z = [1.0, 0.0];
        let out = c.calibrate(&a, &z, 1.0).unwrap();
        let row1 = c.calibrate(&ActionChunk::single(a.row(1).to_vec()).unwrap(), &z, 1.0).unwrap();
        close(out.row(1), row1.as_slice());
        let b = ActionChunk::new(2, 3, vec![0.0; 6]).unwrap();
        let batch = c.calibrate_batch(&[a.clone(), b.clone()], &[&z, &[0.0, 1.0]], 1.0).unwrap();
        close(batch[0].as_slice(), out.as_slice());
        close(batch[1].as_slice(), c.calibrate(&b, &[0.0, 1.0], 1.0).unwrap().as_slice());
    }

    #[test]
    fn residual_scale_interpolates() {
        let c = random_calibrator(Layout::FlattenedChunk, 4, 1);
        let a = ActionChunk::new(2, 2, vec![0.1, 0.2, 0.3, 0.4]).unwrap();
        let full = c.calibrate(&a, &[1.0], 1.0).unwrap();
        let half = c.calibrate(&a, &[1.0], 0.5).unwrap();
        assert_eq!(c.calibrate(&a, &[1.0], 0.0).unwrap(), a);
        for i in 0..4 {
            let mid = 0.5 * (a.as_slice()[i] + full.as_slice()[i]);
            assert!((half.as_slice()[i] - mid).abs() < 1e-6);
        }
        assert!(c.calibrate(&a, &[1.0], -1.0).unwrap_err().to_string().contains(">= 0"));
        assert!(c.calibrate(&a, &[1.0], f32::NAN).is_err());
    }

    #[test]
    fn wrong_dims_are_named() {
        let c = random_calibrator(Layout::PerStep, 7, 3);
        let e = c
            .calibrate(&ActionChunk::new(10, 6, vec![0.0; 60]).unwrap(), &[0.0; 3], 1.0)
            .unwrap_err();
        assert!(e.to_string().contains("expected 7") && e.to_string().contains("per_step"), "{e}");
        let e = c
            .calibrate(&ActionChunk::new(1, 7, vec![0.0; 7]).unwrap(), &[0.0; 4], 1.0)
            .unwrap_err();
        assert!(e.to_string().contains("4 dims, expected 3"), "{e}");
        let e = c
            .calibrate(&ActionChunk::new(1, 7, vec![0.0; 7]).unwrap(), &[0.0, f32::NAN, 0.0], 1.0)
            .unwrap_err();
        assert!(e.to_string().contains("NaN"), "{e}");
        let f = random_calibrator(Layout::FlattenedChunk, 56, 3);
        let e = f
            .calibrate(&ActionChunk::new(10, 7, vec![0.0; 70]).unwrap(), &[0.0; 3], 1.0)
            .unwrap_err();
        assert!(e.to_string().contains("expected 56"), "{e}");
        assert!(c.calibrate_flat(&[0.0; 10], &[0.0; 3], 1.0).is_err());
    }
}
