//! Training end to end on stale-carrier records: the trained core separates break from control
//! on held-out states, runs repeat bit for bit under one seed, best-by-val is kept.

use bas_core::checkpoint::{ActionSpace, Checkpoint, Provenance};
use bas_core::diagnostics::{RecordMetrics, Summary};
use bas_core::objective::Preset;
use bas_core::records::{RecordSet, Split};
use bas_core::synth::{SynthConfig, generate};
use bas_core::train::{
    EncoderChoice, EncoderKind, TrainConfig, fit_encoder, history_csv, history_json, train,
};

fn record_set(states: usize, horizon: usize) -> RecordSet {
    let recs = generate(&SynthConfig { states, horizon, ..Default::default() });
    RecordSet::from_json_bytes(serde_json::to_string(&recs).unwrap().as_bytes()).unwrap()
}

/// Break-farther-than-control rate (clean reference) on the test split.
fn test_rate(set: &RecordSet, ckpt: Option<&Checkpoint>) -> f64 {
    let enc = ckpt.map(|c| c.encoder(None).unwrap());
    let to32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let rows: Vec<RecordMetrics> = set
        .split(Split::Test)
        .iter()
        .map(|r| {
            let cal = |a: &[f64], text: &str| match (ckpt, &enc) {
                (Some(c), Some(e)) => {
                    c.calibrator.calibrate_flat(&to32(a), &e.encode(text).unwrap(), 1.0).unwrap()
                }
                _ => to32(a),
            };
            RecordMetrics::new(
                r.name(0),
                r.case_id.clone(),
                &cal(&r.clean_base_action, &r.clean_instruction),
                &cal(&r.control_base_action, &r.control_instruction),
                &cal(&r.break_base_action, &r.break_instruction),
                &to32(&r.expert_action),
            )
        })
        .collect();
    Summary::of(&rows).break_gt_control_rate_clean_ref
}

#[test]
fn trained_core_puts_break_farther_than_control_on_held_out_records() {
    let set = record_set(400, 1);
    let cfg = TrainConfig::preset(Preset::PaperThreeComponent);
    let enc = fit_encoder(&set, &EncoderChoice::Bow).unwrap();
    let out = train(&set, enc.clone(), &cfg, &mut |_| {}).unwrap();
    let ckpt = Checkpoint::new(
        out.calibrator,
        enc.spec(),
        &ActionSpace::default(),
        Provenance {
            source: "test".into(),
            records_sha256: Some(set.sha256.clone()),
            record_count: Some(400),
            seed: Some(7),
            carrier: None,
            bas_version: "test".into(),
        },
    )
    .unwrap();
    let frozen = test_rate(&set, None);
    let core = test_rate(&set, Some(&ckpt));
    assert!(core >= 0.9, "core break-farther rate {core}");
    assert!(frozen < 0.8, "the stale carrier itself should not separate (frozen rate {frozen})");
    assert_eq!(out.test_metrics.unwrap().break_gt_control_rate_clean_ref, core);
}

#[test]
fn same_seed_same_weights_and_best_by_val_is_first_minimum() {
    let set = record_set(120, 10);
    let cfg = TrainConfig { epochs: 8, action_dim: Some(7), ..TrainConfig::preset(Preset::Legacy) };
    let enc = fit_encoder(&set, &EncoderChoice::Hash { dim: 64 }).unwrap();
    let a = train(&set, enc.clone(), &cfg, &mut |_| {}).unwrap();
    let mut seen = 0;
    let b = train(&set, enc.clone(), &cfg, &mut |_| seen += 1).unwrap();
    assert_eq!(seen, 8);
    assert_eq!(a.calibrator, b.calibrator);
    let c = train(&set, enc, &TrainConfig { seed: 8, ..cfg.clone() }, &mut |_| {}).unwrap();
    assert_ne!(a.calibrator, c.calibrator);

    let vals: Vec<f64> = a.history.iter().map(|r| r.val.total).collect();
    let min = vals.iter().cloned().fold(f64::INFINITY, f64::min);
    let first = vals.iter().position(|&v| v == min).unwrap() + 1;
    assert_eq!((a.best_epoch, a.best_val_loss_total), (first, min));

    let csv = history_csv(&a.history);
    let header = csv.lines().next().unwrap();
    for key in [
        "epoch",
        "train_loss_total",
        "train_loss_consistency",
        "val_loss_margin_clean",
        "val_loss_anchor",
        "val_loss_redirect",
        "val_mean_clean_ref_gap",
    ] {
        assert!(header.split(',').any(|k| k == key), "{key} missing from {header}");
    }
    assert_eq!(csv.lines().count(), 9);
    assert_eq!(history_json(&a.history)[7]["epoch"], 8.0);
}

#[test]
fn bad_training_inputs_are_named() {
    let set = record_set(40, 2);
    let enc = fit_encoder(&set, &EncoderChoice::Bow).unwrap();
    let cfg =
        TrainConfig { action_dim: Some(5), ..TrainConfig::preset(Preset::PaperThreeComponent) };
    let e = train(&set, enc.clone(), &cfg, &mut |_| {}).err().unwrap().to_string();
    assert!(e.contains("row width") && e.contains("14 values"), "{e}");
    let e = train(
        &set,
        enc,
        &TrainConfig { lr: -1.0, ..TrainConfig::preset(Preset::Legacy) },
        &mut |_| {},
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("lr = -1"), "{e}");
    let e = "glove".parse::<EncoderKind>().err().unwrap().to_string();
    assert!(e.contains("unknown encoder `glove`") && e.contains("bow, hash, minilm"), "{e}");
}
