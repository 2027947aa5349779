//! Every campaign committed under `docs/sim-results/` with its rows (`plan.json` and
//! `episodes.jsonl.gz`): `bas report` regenerates its committed `report.md` from the rows, the
//! plan is complete, and the carrier and checkpoints the plan names are the committed files (their
//! sha256 as recorded when the campaign ran).

use bas_eval::campaign::{digest_dir, load_summary};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The committed campaign directories (those with rows), found by walking docs/sim-results.
fn campaigns(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            campaigns(&p, out);
        } else if p.file_name().is_some_and(|n| n == "episodes.jsonl.gz") {
            out.push(dir.to_path_buf());
        }
    }
}

#[test]
fn committed_rows_regenerate_their_tables_against_the_committed_files() {
    let mut dirs = Vec::new();
    campaigns(&root().join("docs/sim-results"), &mut dirs);
    dirs.sort();
    let names: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
    assert!(
        names.iter().any(|n| n.ends_with("breaking-ten")),
        "the headline breaking campaign's rows are committed: {names:?}"
    );
    for dir in &dirs {
        let s = load_summary(dir).unwrap();
        assert_eq!(
            s.episodes_done,
            s.episodes_planned,
            "{}: every planned episode has its row",
            dir.display()
        );
        let want = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert!(
            bas_eval::report::markdown(&s) == want,
            "{}: report.md is not what `bas report --campaign` makes of the rows",
            dir.display()
        );
        for (path, sha) in &s.plan.files {
            assert_eq!(
                &digest_dir(&root().join(path)).unwrap(),
                sha,
                "{}: {path} is not the file the campaign ran with",
                dir.display()
            );
        }
    }
}
