//! Replays the committed corpus of every fuzz target (`fuzz/corpus/<target>/`: the seeds and the
//! inputs that reached new code) and the inputs of crashes found and fixed
//! (`fuzz/regressions/<target>/`) through its body on stable: each must pass in every test run.
//! Longer runs: `scripts/fuzz.sh`.

use std::path::{Path, PathBuf};

fn corpus(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus").join(target)
}

/// Inputs of crashes found and fixed, kept under their own names (minimising the corpus renames
/// what it keeps).
fn regressions(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/regressions").join(target)
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = match std::fs::read_dir(dir) {
        Ok(d) => d.map(|e| e.expect("a corpus entry").path()).collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => panic!("{}: {e}", dir.display()),
    };
    files.sort();
    files
}

#[test]
fn every_target_passes_its_committed_corpus() {
    for (name, body) in bas_fuzz::NAMES.iter().zip(bas_fuzz::TARGETS) {
        let dir = corpus(name);
        let kept = files(&dir);
        // Every target has at least its seeds.
        assert!(!kept.is_empty(), "{name}: no corpus in {}", dir.display());
        for f in kept.iter().chain(&files(&regressions(name))) {
            let data = std::fs::read(f).expect("a corpus file");
            let r = std::panic::catch_unwind(|| body(&data));
            assert!(r.is_ok(), "{name}: {} fails its property", f.display());
        }
    }
}

#[test]
fn the_seeds_are_what_the_targets_accept() {
    // The seeds exercise the success paths, so a refusal here means the seed or the split
    // functions drifted from the wire.
    let (h, p) = bas_fuzz::good_calibrate();
    let bytes = bas_fuzz::request_bytes(&h, &p);
    let (h2, p2) = bas_fuzz::split_request(&bytes);
    assert_eq!(h, h2);
    assert_eq!(p, p2);
    for (name, seed) in bas_fuzz::seeds() {
        let target = name.split('/').next().expect("a target");
        assert!(bas_fuzz::NAMES.contains(&target), "{name}");
        let accepted = match target {
            "request" => bas_fuzz::answer(&seed).0 == bas_service::wire::status::OK,
            "probe_size" => {
                let (w, h) = (
                    u32::from_le_bytes(seed[0..4].try_into().unwrap()),
                    u32::from_le_bytes(seed[4..8].try_into().unwrap()),
                );
                let rgb = &seed[9..9 + (w * h * 3) as usize];
                bas_gate::Probe::default()
                    .apply(rgb, w as usize, h as usize, bas_gate::ProbeMask::None)
                    .is_ok()
            }
            "can_frame" => {
                let f = bas_piper::CanFrame {
                    id: u16::from_le_bytes([seed[1], seed[2]]),
                    len: seed[3],
                    data: seed[4..12].try_into().unwrap(),
                };
                bas_piper::Codec::default().decode(&f).is_ok()
                    && bas_piper::CanFrame::parse(std::str::from_utf8(&seed[12..]).unwrap()).is_ok()
            }
            "records" => bas_core::records::RecordSet::from_json_bytes(&seed).is_ok(),
            "checkpoint" => {
                let (json, weights) = bas_fuzz::two_parts(&seed).unwrap();
                bas_core::checkpoint::Checkpoint::from_bytes(
                    json,
                    weights,
                    std::path::Path::new("seed"),
                )
                .is_ok()
            }
            "proxy_msgpack" => {
                let (obs, resp) = bas_fuzz::two_parts(&seed).unwrap();
                let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("../../assets/default-checkpoint");
                let ckpt = bas_core::checkpoint::Checkpoint::load(&dir).unwrap();
                let cal =
                    bas_gate::Calibrator::new(ckpt, None, bas_gate::GateConfig::default()).unwrap();
                let prompt = bas_service::proxy::observation_prompt(obs).unwrap();
                bas_service::proxy::calibrated_response(
                    resp,
                    &prompt,
                    &cal,
                    bas_gate::Mode::Core,
                    0,
                )
                .is_ok()
            }
            // A conversation's seed passes its own property (the corpus test runs it).
            "proxy_conversation" => {
                bas_fuzz::proxy_conversation(&seed);
                true
            }
            other => panic!("no check for {other}"),
        };
        assert!(accepted, "seed {name} is refused");
    }
    assert_eq!(
        bas_fuzz::two_parts(&bas_fuzz::two_parts_bytes(b"ab", b"cde")),
        Some((&b"ab"[..], &b"cde"[..]))
    );
    assert_eq!(bas_fuzz::two_parts(&[5, 0, 1]), None, "a first part longer than the input");
}

/// `BAS_WRITE_SEEDS=1 cargo test -p bas-fuzz --test corpus` writes the seeds into the corpus
/// (after a wire change); otherwise it checks that each seed is in it.
#[test]
fn the_corpus_holds_the_seeds() {
    let write = std::env::var_os("BAS_WRITE_SEEDS").is_some();
    for (name, seed) in bas_fuzz::seeds() {
        let (target, file) = name.split_once('/').expect("target/file");
        let path = corpus(target).join(format!("seed-{file}"));
        if write {
            std::fs::create_dir_all(corpus(target)).expect("the corpus directory");
            std::fs::write(&path, &seed).expect("a seed file");
        }
        let kept = std::fs::read(&path)
            .unwrap_or_else(|e| panic!("{}: {e} (BAS_WRITE_SEEDS=1 writes it)", path.display()));
        assert_eq!(
            kept,
            seed,
            "{} differs from its seed (BAS_WRITE_SEEDS=1 rewrites it)",
            path.display()
        );
    }
}
