//! The residual network of r_theta: Linear(in, h) -> ReLU -> Linear(h, h) -> ReLU -> Linear(h, out)
//! -> tanh, with its analytic backward pass. Generic over f32 (serving, training) and f64
//! (gradient checks). Parameters live in one flat vector so the optimiser sees one slice;
//! matrices are row-major PyTorch-shaped [out, in] and multiplied with faer.

use faer::{Accum, MatMut, MatRef, Par};

/// The float types the network runs in.
pub trait Real:
    faer::traits::RealField + num_traits::Float + Copy + Send + Sync + std::fmt::Debug + 'static
{
    fn of(x: f64) -> Self;
}
impl Real for f32 {
    fn of(x: f64) -> Self {
        x as f32
    }
}
impl Real for f64 {
    fn of(x: f64) -> Self {
        x
    }
}

/// Shape of the three layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MlpShape {
    pub input: usize,
    pub hidden: usize,
    pub output: usize,
}

impl MlpShape {
    /// Offsets of w1, b1, w2, b2, w3, b3 in the flat parameter vector, and its length.
    fn offsets(&self) -> [usize; 7] {
        let (i, h, o) = (self.input, self.hidden, self.output);
        let mut off = [0; 7];
        let sizes = [h * i, h, h * h, h, o * h, o];
        for k in 0..6 {
            off[k + 1] = off[k] + sizes[k];
        }
        off
    }
    pub fn num_params(&self) -> usize {
        self.offsets()[6]
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Mlp<T> {
    shape: MlpShape,
    params: Vec<T>,
}

/// Activations kept by `forward` for `backward`.
pub struct Tape<T> {
    n: usize,
    h1: Vec<T>,
    h2: Vec<T>,
    /// tanh of the last layer, [n x out].
    pub out: Vec<T>,
}

fn view<T: Real>(data: &[T], rows: usize, cols: usize) -> MatRef<'_, T> {
    MatRef::from_row_major_slice(data, rows, cols)
}
fn view_mut<T: Real>(data: &mut [T], rows: usize, cols: usize) -> MatMut<'_, T> {
    MatMut::from_row_major_slice_mut(data, rows, cols)
}

/// y[n x o] = x[n x i] W^T + b, with W [o x i] row-major.
fn linear<T: Real>(x: MatRef<'_, T>, w: MatRef<'_, T>, b: &[T], y: &mut [T]) {
    let o = b.len();
    for row in y.chunks_exact_mut(o) {
        row.copy_from_slice(b);
    }
    let n = y.len() / o;
    faer::linalg::matmul::matmul(
        view_mut(y, n, o),
        Accum::Add,
        x,
        w.transpose(),
        T::one(),
        Par::Seq,
    );
}

/// tanh(x) = 1 - 2 / (exp(2x) + 1): exp is several times cheaper than libm's tanh and this form
/// is within ~1e-7 (absolute) of it; training and serving both use it, so they agree exactly.
#[inline]
pub fn tanh<T: Real>(x: T) -> T {
    let two = T::one() + T::one();
    T::one() - two / (num_traits::Float::exp(two * x) + T::one())
}

fn relu<T: Real>(xs: &mut [T]) {
    xs.iter_mut().for_each(|v| *v = v.max(T::zero()));
}

impl<T: Real> Mlp<T> {
    /// Zero-initialised last layer (so the calibrator starts as the exact identity), the first
    /// two layers with PyTorch's default Linear init U(-1/sqrt(in), 1/sqrt(in)).
    pub fn new_identity(shape: MlpShape, rng: &mut impl rand::Rng) -> Self {
        let off = shape.offsets();
        let mut params = vec![T::zero(); shape.num_params()];
        let fill = |p: &mut [T], fan_in: usize, rng: &mut dyn rand::RngCore| {
            let bound = 1.0 / (fan_in as f64).sqrt();
            for v in p {
                *v = T::of(rand::Rng::random_range(rng, -bound..bound));
            }
        };
        fill(&mut params[off[0]..off[2]], shape.input, rng);
        fill(&mut params[off[2]..off[4]], shape.hidden, rng);
        Self { shape, params }
    }

    pub fn from_params(shape: MlpShape, params: Vec<T>) -> Option<Self> {
        (params.len() == shape.num_params()).then_some(Self { shape, params })
    }

    pub fn shape(&self) -> MlpShape {
        self.shape
    }
    pub fn params(&self) -> &[T] {
        &self.params
    }
    pub fn params_mut(&mut self) -> &mut [T] {
        &mut self.params
    }

    /// (w1, b1, w2, b2, w3, b3) as flat row-major slices.
    pub fn layers(&self) -> [&[T]; 6] {
        let o = self.shape.offsets();
        std::array::from_fn(|k| &self.params[o[k]..o[k + 1]])
    }

    /// Full forward over `n` rows of `x` [n x input]; keeps the activations.
    pub fn forward(&self, x: &[T], n: usize) -> Tape<T> {
        let s = self.shape;
        let [w1, b1, w2, b2, w3, b3] = self.layers();
        let mut h1 = vec![T::zero(); n * s.hidden];
        linear(view(x, n, s.input), view(w1, s.hidden, s.input), b1, &mut h1);
        relu(&mut h1);
        let mut h2 = vec![T::zero(); n * s.hidden];
        linear(view(&h1, n, s.hidden), view(w2, s.hidden, s.hidden), b2, &mut h2);
        relu(&mut h2);
        let mut out = vec![T::zero(); n * s.output];
        linear(view(&h2, n, s.hidden), view(w3, s.output, s.hidden), b3, &mut out);
        out.iter_mut().for_each(|v| *v = tanh(*v));
        Tape { n, h1, h2, out }
    }

    /// Gradient of a loss w.r.t. the parameters, given dL/d(tanh output) `d_out` [n x out] and the
    /// forward's input `x` [n x input]. Returns the flat gradient (same layout as `params`).
    pub fn backward(&self, x: &[T], tape: &Tape<T>, d_out: &[T]) -> Vec<T> {
        let s = self.shape;
        let n = tape.n;
        let [_, _, w2, _, w3, _] = self.layers();
        let off = s.offsets();
        let mut grad = vec![T::zero(); s.num_params()];

        // Through tanh: d pre3 = d_out * (1 - t^2).
        let d3: Vec<T> =
            d_out.iter().zip(&tape.out).map(|(&g, &t)| g * (T::one() - t * t)).collect();
        let d2 =
            self.layer_grad(&mut grad[off[4]..off[6]], &d3, &tape.h2, w3, n, s.output, s.hidden);
        let d2 = mask_relu(d2, &tape.h2);
        let d1 =
            self.layer_grad(&mut grad[off[2]..off[4]], &d2, &tape.h1, w2, n, s.hidden, s.hidden);
        let d1 = mask_relu(d1, &tape.h1);
        // First layer: no gradient w.r.t. the input is needed.
        let (gw, gb) = grad[off[0]..off[2]].split_at_mut(s.hidden * s.input);
        weight_grad(gw, gb, &d1, x, n, s.hidden, s.input);
        grad
    }

    /// Fills dW = d^T input, db = colsum(d) into `g` ([w | b]); returns d(input) = d W.
    fn layer_grad(
        &self,
        g: &mut [T],
        d: &[T],
        input: &[T],
        w: &[T],
        n: usize,
        o: usize,
        i: usize,
    ) -> Vec<T> {
        let (gw, gb) = g.split_at_mut(o * i);
        weight_grad(gw, gb, d, input, n, o, i);
        let mut d_in = vec![T::zero(); n * i];
        faer::linalg::matmul::matmul(
            view_mut(&mut d_in, n, i),
            Accum::Replace,
            view(d, n, o),
            view(w, o, i),
            T::one(),
            Par::Seq,
        );
        d_in
    }
}

fn weight_grad<T: Real>(
    gw: &mut [T],
    gb: &mut [T],
    d: &[T],
    input: &[T],
    n: usize,
    o: usize,
    i: usize,
) {
    faer::linalg::matmul::matmul(
        view_mut(gw, o, i),
        Accum::Replace,
        view(d, n, o).transpose(),
        view(input, n, i),
        T::one(),
        Par::Seq,
    );
    gb.iter_mut().for_each(|v| *v = T::zero());
    for row in d.chunks_exact(o) {
        for (b, &v) in gb.iter_mut().zip(row) {
            *b += v;
        }
    }
}

fn mask_relu<T: Real>(mut d: Vec<T>, activated: &[T]) -> Vec<T> {
    for (g, &h) in d.iter_mut().zip(activated) {
        if h <= T::zero() {
            *g = T::zero();
        }
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn fast_tanh_is_close_to_libm() {
        for i in -4000..4000 {
            let x = i as f32 * 0.005;
            assert!((tanh(x) - x.tanh()).abs() < 2e-7, "{x}");
            assert!((tanh(f64::from(x)) - f64::from(x).tanh()).abs() < 1e-15);
        }
        assert_eq!(tanh(100.0f32), 1.0);
        assert_eq!(tanh(-100.0f32), -1.0);
    }

    #[test]
    fn fresh_network_outputs_exact_zero() {
        let shape = MlpShape { input: 5, hidden: 8, output: 3 };
        let mlp = Mlp::<f32>::new_identity(shape, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let t = mlp.forward(&[0.3; 10], 2);
        assert!(t.out.iter().all(|&v| v == 0.0));
        assert_eq!(mlp.params().len(), 5 * 8 + 8 + 64 + 8 + 24 + 3);
    }
}
