//! The serving forward allocates nothing per call: heap allocations on this thread are
//! counted by a global allocator around a feature-cache hit plus `calibrate_into`.

use bas_core::features::{BowEncoder, CachedEncoder};
use bas_core::mlp::{Mlp, MlpShape};
use bas_core::{Layout, ResidualCalibrator};
use std::sync::Arc;

#[path = "support/counting.rs"]
mod counting;
use counting::allocations_in;

#[test]
fn a_served_chunk_allocates_nothing_after_the_first() {
    const TEXT: &str = "pick up the milk and place it in the basket";
    let bow = BowEncoder::fit([TEXT, "pick up the butter and place it in the basket"]).unwrap();
    let cache = CachedEncoder::new(Arc::new(bow));
    let dim = cache.features(TEXT).unwrap().len();
    // The benches' shape: hidden 64, every layer large enough for faer's SIMD kernels.
    let shape = MlpShape { input: 7 + dim, hidden: 64, output: 7 };
    let params = (0..shape.num_params()).map(|i| ((i as f32) * 0.618).sin() * 0.1).collect();
    let cal = ResidualCalibrator::from_mlp(
        Layout::PerStep,
        7,
        dim,
        0.35,
        Mlp::from_params(shape, params).unwrap(),
    )
    .unwrap();
    for horizon in [8usize, 10, 50] {
        let base: Vec<f32> = (0..horizon * 7).map(|i| (i as f32 * 0.1).sin() * 0.5).collect();
        let mut out = vec![0f32; base.len()];
        // The first call of the largest size so far grows this thread's scratch.
        cal.calibrate_into(&base, &cache.features(TEXT).unwrap(), 1.0, &mut out).unwrap();
        let n = allocations_in(|| {
            for _ in 0..100 {
                let z = cache.features(TEXT).unwrap();
                cal.calibrate_into(&base, &z, 1.0, &mut out).unwrap();
            }
        });
        assert_eq!(n, 0, "{horizon} x 7: {n} allocations in 100 calls");
        // The counter sees allocations: the allocating API is counted.
        let chunk = bas_core::ActionChunk::new(horizon, 7, base.clone()).unwrap();
        let z = cache.features(TEXT).unwrap();
        assert!(allocations_in(|| drop(cal.calibrate(&chunk, &z, 1.0).unwrap())) >= 1);
        // And the result is the allocating API's.
        assert_eq!(cal.calibrate(&chunk, &z, 1.0).unwrap().as_slice(), &out[..]);
    }
}
