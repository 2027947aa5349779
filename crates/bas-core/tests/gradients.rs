//! Analytic gradients of the full objective against central finite differences in f64, for every
//! preset, both reductions, both layouts, and the redirect term.

use bas_core::features::{CachedEncoder, HashEncoder};
use bas_core::mlp::{Mlp, MlpShape};
use bas_core::objective::{ObjectiveConfig, Preset, Reduction};
use bas_core::records::RecordSet;
use bas_core::train::{Prepared, loss_and_grad};
use rand::{Rng, SeedableRng};
use std::sync::Arc;

fn records(dim: usize, n: usize, redirect: bool) -> RecordSet {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut v = Vec::new();
    for i in 0..n {
        let mut a =
            |s: f64| -> Vec<f64> { (0..dim).map(|_| s + rng.random_range(-0.3..0.3)).collect() };
        let mut r = serde_json::json!({
            "record_id": format!("r{i}"), "case_id": "c", "family": "target_object",
            "split": if i % 4 == 3 { "val" } else { "train" },
            "clean_instruction": "pick up the milk", "control_instruction": "grab the milk please",
            "break_instruction": "pick up the ketchup",
            "clean_base_action": a(0.1), "control_base_action": a(0.1), "break_base_action": a(0.1), "expert_action": a(0.2),
        });
        if redirect && i % 2 == 0 {
            r["break_expert_action"] = serde_json::json!(a(-0.2));
        }
        v.push(r);
    }
    RecordSet::from_json_bytes(serde_json::to_string(&v).unwrap().as_bytes()).unwrap()
}

fn check(cfg: &ObjectiveConfig, dim: usize, action_dim: usize, redirect: bool) {
    let set = records(dim, 6, redirect);
    let enc = CachedEncoder::new(Arc::new(HashEncoder::new(8).unwrap()));
    let all: Vec<_> = set.records.iter().collect();
    let data = Prepared::new(&all, &enc).unwrap();
    let shape = MlpShape { input: action_dim + 8, hidden: 6, output: action_dim };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut mlp = Mlp::<f64>::new_identity(shape, &mut rng);
    // A non-zero last layer so every path carries gradient.
    for p in mlp.params_mut() {
        *p = rng.random_range(-0.6..0.6);
    }
    let idx: Vec<usize> = (0..6).collect();
    let delta = 0.35;
    let (_, grad, _) = loss_and_grad(&mlp, delta, action_dim, &data, &idx, cfg, true);
    let grad = grad.unwrap();
    let h = 1e-6;
    let mut worst = 0f64;
    for k in 0..mlp.params().len() {
        let orig = mlp.params()[k];
        mlp.params_mut()[k] = orig + h;
        let (up, _, _) = loss_and_grad(&mlp, delta, action_dim, &data, &idx, cfg, false);
        mlp.params_mut()[k] = orig - h;
        let (down, _, _) = loss_and_grad(&mlp, delta, action_dim, &data, &idx, cfg, false);
        mlp.params_mut()[k] = orig;
        let fd = (up.total - down.total) / (2.0 * h);
        let err = (fd - grad[k]).abs() / (1e-6 + fd.abs().max(grad[k].abs()));
        worst = worst.max(err.min((fd - grad[k]).abs() / 1e-7));
    }
    assert!(
        worst < 1e-4,
        "{:?} {:?} dim {dim}/{action_dim}: worst relative error {worst}",
        cfg.objective_preset,
        cfg.squared_error_reduction
    );
}

#[test]
fn gradients_match_finite_differences_for_every_preset_and_reduction() {
    for p in [
        Preset::Legacy,
        Preset::PaperThreeComponent,
        Preset::PaperWithoutConsistency,
        Preset::PaperWithoutSeparation,
    ] {
        for red in [Reduction::Mean, Reduction::SumLastMean] {
            let cfg =
                ObjectiveConfig { squared_error_reduction: red, ..ObjectiveConfig::preset(p) };
            check(&cfg, 4, 4, false); // one action per record
            check(&cfg, 6, 3, false); // per_step rows of a 2 x 3 chunk
        }
    }
}

#[test]
fn redirect_gradient_matches_finite_differences() {
    let cfg = ObjectiveConfig {
        lambda_redirect: 0.7,
        ..ObjectiveConfig::preset(Preset::PaperThreeComponent)
    };
    check(&cfg, 4, 4, true);
    let cfg = ObjectiveConfig { lambda_redirect: 0.7, ..ObjectiveConfig::preset(Preset::Legacy) };
    check(&cfg, 6, 3, true);
}
