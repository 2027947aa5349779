//! The carrier's network, features, training and files.

use super::*;

fn vocab() -> InstructionFeature {
    InstructionFeature::Bow {
        vocabulary: ["pick", "up", "the", "milk", "ketchup"].map(String::from).to_vec(),
    }
}

#[test]
fn same_seed_same_network_and_save_load_round_trip() {
    let a = Carrier::new(CarrierConfig::new(vocab()), 3).unwrap();
    let b = Carrier::new(CarrierConfig::new(vocab()), 3).unwrap();
    let img = vec![128u8; 64 * 64 * 3];
    let z = a.instruction_features("pick up the milk").unwrap();
    assert_eq!(z, vec![1.0, 1.0, 1.0, 1.0, 0.0]);
    let (oa, ob) =
        (a.forward(&img, &[0.1; 8], &z).unwrap(), b.forward(&img, &[0.1; 8], &z).unwrap());
    assert_eq!(oa.chunk, ob.chunk);
    assert_eq!((oa.chunk.len(), oa.mid.len(), oa.late.len()), (56, 32, 256));
    let dir = std::env::temp_dir().join(format!("bas-carrier-{}", std::process::id()));
    a.save(&dir).unwrap();
    let c = Carrier::load(&dir).unwrap();
    assert_eq!(c.forward(&img, &[0.1; 8], &z).unwrap().chunk, oa.chunk);
    std::fs::remove_dir_all(&dir).unwrap();
    let other = Carrier::new(CarrierConfig::new(vocab()), 4).unwrap();
    assert_ne!(other.forward(&img, &[0.1; 8], &z).unwrap().chunk, oa.chunk);
}

#[test]
fn bad_inputs_are_refused_with_the_expected_sizes() {
    let a = Carrier::new(CarrierConfig::new(vocab()), 3).unwrap();
    let e = a.forward(&[0u8; 10], &[0.0; 8], &[0.0; 5]).unwrap_err().to_string();
    assert!(e.contains("expected 1 x 64 x 64 x 3"), "{e}");
    let e = a.forward(&vec![0u8; 64 * 64 * 3], &[0.0; 8], &[0.0; 2]).unwrap_err().to_string();
    assert!(e.contains("expected 5"), "{e}");
}

#[test]
fn a_minilm_feature_comes_from_its_cache_and_sizes_the_network() {
    let cache: BTreeMap<String, Vec<f32>> =
        [("pick up the milk", 0.6), ("pick up the ketchup", -0.6)]
            .into_iter()
            .map(|(t, v)| (t.to_string(), vec![v, 0.8, 0.0]))
            .collect();
    let c = Carrier::new(CarrierConfig::new(InstructionFeature::Minilm { cache }), 3).unwrap();
    let z = c.instruction_features("pick up the ketchup").unwrap();
    assert_eq!(z, vec![-0.6, 0.8, 0.0]);
    assert_eq!(c.forward(&vec![0u8; 64 * 64 * 3], &[0.0; 8], &z).unwrap().chunk.len(), 56);
    let e = c.forward(&vec![0u8; 64 * 64 * 3], &[0.0; 8], &[0.0; 384]).unwrap_err().to_string();
    assert!(e.contains("expected 3"), "{e}");
    let e =
        Carrier::new(CarrierConfig::new(InstructionFeature::Minilm { cache: BTreeMap::new() }), 3)
            .err()
            .unwrap()
            .to_string();
    assert!(e.contains("empty cache"), "{e}");
    // Saved with each cached vector on one line, and read back the same.
    let dir = std::env::temp_dir().join(format!("bas-carrier-minilm-{}", std::process::id()));
    c.save(&dir).unwrap();
    let text = std::fs::read_to_string(dir.join("carrier.json")).unwrap();
    assert!(text.contains("\"pick up the ketchup\": [-0.6, 0.8, 0.0]"), "{text}");
    assert_eq!(Carrier::load(&dir).unwrap().config, c.config);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_appearance_grid_widens_the_network_and_must_divide_the_map() {
    let mut cfg = CarrierConfig::new(vocab());
    cfg.appearance_grid = 4;
    let c = Carrier::new(cfg.clone(), 3).unwrap();
    let fc1 = c.varmap.data().lock().unwrap()["fc1.weight"].dims().to_vec();
    assert_eq!(fc1, vec![256, 64 + 8 + 5 + 32 * 16]);
    let img = vec![90u8; 64 * 64 * 3];
    let z = c.instruction_features("pick up the milk").unwrap();
    assert_eq!(c.forward(&img, &[0.0; 8], &z).unwrap().chunk.len(), 56);
    cfg.appearance_grid = 5;
    let e = Carrier::new(cfg, 3).err().unwrap().to_string();
    assert!(e.contains("appearance grid 5: expected a divisor of the last conv's side 12"), "{e}");
}

#[test]
fn dropped_instructions_are_the_null_feature_and_bad_fit_options_are_refused() {
    let c = Carrier::new(CarrierConfig::new(vocab()), 3).unwrap();
    let mut s = Samples::new(64, 8);
    for w in ["pick up the milk", "pick up the ketchup"] {
        s.push_demo(w, &[vec![0u8; 64 * 64 * 3]], &[[0.0; 8]], &[[0.0; 7]]);
    }
    let table: Vec<Vec<f32>> = s.texts.iter().map(|t| c.instruction_features(t).unwrap()).collect();
    let (_, _, z, _) = c.batch(&s, &[0, 1], &table, None, None, Some(&[false, true])).unwrap();
    assert_eq!(z.to_vec2::<f32>().unwrap(), vec![vec![0.0; 5], vec![1.0, 1.0, 1.0, 0.0, 1.0]]);
    let (_, _, z, _) = c.batch(&s, &[0, 1], &table, None, None, None).unwrap();
    assert_eq!(z.to_vec2::<f32>().unwrap()[0], vec![1.0, 1.0, 1.0, 1.0, 0.0]);
    for (o, msg) in [
        (FitOptions { z_dropout: 1.0, ..Default::default() }, "z dropout 1"),
        (FitOptions { z_dropout: f32::NAN, ..Default::default() }, "z dropout NaN"),
        (
            FitOptions { epochs: 4, language_free_epochs: 4, ..Default::default() },
            "4 language-free epochs of 4",
        ),
        (FitOptions { batch: 0, ..Default::default() }, "batch 0"),
        (FitOptions { lr: -1.0, ..Default::default() }, "learning rate -1"),
        (
            FitOptions {
                color_jitter: ColorJitter { contrast: 1.5, ..ColorJitter::OPENPI },
                ..Default::default()
            },
            "color jitter 0.3,1.5,0.5",
        ),
    ] {
        let e = o.validate().unwrap_err().to_string();
        assert!(e.contains(msg), "{e}");
    }
}

/// BC drives the loss down on a learnable mapping: the target chunk is the instruction's word
/// (milk -> +0.5, ketchup -> -0.5) on x, and where a bright patch is in the image on y.
#[test]
fn fit_learns_words_and_pixels() {
    let mut c = Carrier::new(CarrierConfig::new(vocab()), 1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let patch = |col: usize| {
        let mut img = vec![60u8; 64 * 64 * 3];
        for r in 28..36 {
            for x in col..col + 8 {
                img[(r * 64 + x) * 3..(r * 64 + x) * 3 + 3].fill(240);
            }
        }
        img
    };
    let mut make = |n: usize| {
        let mut s = Samples::new(64, 8);
        for i in 0..n {
            let word = if i % 2 == 0 { "milk" } else { "ketchup" };
            let col: usize = rng.random_range(0..56);
            let x = if word == "milk" { 0.5 } else { -0.5 };
            let y = col as f32 / 56.0 - 0.5;
            s.push_demo(
                &format!("pick up the {word}"),
                &[patch(col)],
                &[[0.0; 8]],
                &[[x, y, 0.0, 0.0, 0.0, 0.0, 1.0]],
            );
        }
        s
    };
    let (train, val) = (make(256), make(64));
    let history = c
        .fit(
            &train,
            &val,
            &FitOptions { epochs: 30, batch: 32, lr: 3e-3, seed: 2, ..Default::default() },
            |_, _| {},
        )
        .unwrap();
    let (first, last) = (&history[0], history.last().unwrap());
    assert!(last.val_mse < 0.2 * first.val_mse && last.val_mse < 0.01, "{history:?}");
    let z = c.instruction_features("pick up the ketchup").unwrap();
    let out = c.forward(&patch(42), &[0.0; 8], &z).unwrap();
    assert!(
        (out.chunk[0] + 0.5).abs() < 0.15 && (out.chunk[1] - 0.25).abs() < 0.15,
        "{:?}",
        &out.chunk[..7]
    );
}

#[test]
fn rows_executed_per_query_can_be_set_within_the_chunk() {
    let a = Carrier::new(CarrierConfig::new(vocab()), 3).unwrap();
    let dir = std::env::temp_dir().join(format!("bas-carrier-execute-{}", std::process::id()));
    a.save(&dir).unwrap();
    assert_eq!(Carrier::load_executing(&dir, None).unwrap().config.execute, 4);
    assert_eq!(Carrier::load_executing(&dir, Some(8)).unwrap().config.execute, 8);
    for bad in [0, 9] {
        let e = Carrier::load_executing(&dir, Some(bad)).err().unwrap().to_string();
        assert!(e.contains(&format!("execute {bad} rows")) && e.contains("1 to 8"), "{e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Colour jitter as openpi's augmax ColorJitter: each factor does what its name says, factors of 1
/// change nothing, and the jittered batch keeps its geometry (a uniform image stays uniform).
#[test]
fn color_jitter_scales_brightness_contrast_and_saturation() {
    let img: Vec<u8> = (0..16 * 16 * 3).map(|i| ((i * 37) % 256) as u8).collect();
    let mut same = img.clone();
    jitter_image(&mut same, 1.0, 1.0, 1.0);
    assert_eq!(same, img);
    let mut dark = img.clone();
    jitter_image(&mut dark, 0.5, 1.0, 1.0);
    assert!(
        dark.iter().zip(&img).all(|(&d, &v)| (f32::from(d) - f32::from(v) * 0.5).abs() <= 0.51)
    );
    let mut grey = img.clone();
    jitter_image(&mut grey, 1.0, 1.0, 0.0);
    assert!(grey.chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]));
    assert_ne!(grey, img);
    let mut flat = img.clone();
    jitter_image(&mut flat, 1.0, 0.0, 1.0);
    assert!(flat.iter().all(|&v| v == flat[0]), "contrast 0 leaves the mean luma everywhere");
    // Drawn factors: off draws nothing and changes nothing; OPENPI changes the image and stays
    // within its ranges (a mid grey moves by at most 30% of its value through brightness).
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut off = img.clone();
    ColorJitter::default().apply(&mut off, &mut rng);
    assert_eq!(off, img);
    let mut mid = vec![128u8; 8 * 8 * 3];
    ColorJitter::OPENPI.apply(&mut mid, &mut rng);
    assert!(mid.iter().all(|&v| v == mid[0]) && (89..=167).contains(&mid[0]), "{}", mid[0]);
    let mut j = img.clone();
    ColorJitter::OPENPI.apply(&mut j, &mut rng);
    assert_ne!(j, img);
    // The flag's text.
    assert_eq!("0.3,0.4,0.5".parse::<ColorJitter>().unwrap(), ColorJitter::OPENPI);
    for bad in ["0.3,0.4", "0.3,0.4,x", "0.3,-0.1,0.5", "2,0,0"] {
        let e = bad.parse::<ColorJitter>().unwrap_err();
        assert!(e.contains("expected"), "{bad}: {e}");
    }
}
