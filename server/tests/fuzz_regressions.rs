//! Replays every input the fuzz targets ever crashed on (`fuzz/regressions/<target>/`), and the
//! well-formed seeds their runs start from (`fuzz/seeds/<target>/`), through the same function the
//! target calls (`nursebot_server::fuzzing`), on stable, in `cargo test`: an input that panics
//! fails this test with the file's name.

use std::path::{Path, PathBuf};

fn inputs(kept: &str, target: &str) -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz")
        .join(kept);
    assert!(root.is_dir(), "{} is missing", root.display());
    // A target that never crashed has no regressions directory (git keeps no empty ones).
    let Ok(entries) = std::fs::read_dir(root.join(target)) else {
        return Vec::new();
    };
    let mut files: Vec<PathBuf> = entries
        .map(|entry| entry.unwrap().path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

#[test]
fn every_kept_crashing_input_and_every_seed_is_answered_without_a_panic() {
    let mut failures = Vec::new();
    let mut seeds = 0;
    for (target, run) in nursebot_server::fuzzing::TARGETS {
        let target_seeds = inputs("seeds", target);
        seeds += target_seeds.len();
        for file in inputs("regressions", target)
            .into_iter()
            .chain(target_seeds)
        {
            let data = std::fs::read(&file).unwrap();
            if std::panic::catch_unwind(|| run(&data)).is_err() {
                failures.push(file.display().to_string());
            }
        }
    }
    assert!(failures.is_empty(), "these inputs panic: {failures:?}");
    assert!(seeds > 0, "no seeds in fuzz/seeds/");
}
