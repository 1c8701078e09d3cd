//! The toolkit as a dependency of another crate: `tests/downstream/` is a crate outside this
//! workspace (its own `[workspace]`) that depends on `ucnc-film`, `ucnc-policies` and
//! `ucnc-rl` by package name, builds a two-knob policy, deploys it in batch, trains it briefly,
//! saves and loads it. This test builds and runs it offline, from its committed lock file, in
//! `target/downstream` (kept between runs: the first build compiles candle, a few minutes on
//! 2 cores; later ones only the toolkit's crates).

use std::path::Path;
use std::process::Command;

#[test]
fn downstream_crate_builds_a_two_knob_policy_deploys_and_trains_it() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the tests crate sits in the workspace root");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "run",
            "--release",
            "--offline",
            "--quiet",
            "--manifest-path",
        ])
        .arg(root.join("tests/downstream/Cargo.toml"))
        .env("CARGO_TARGET_DIR", root.join("target/downstream"))
        .env_remove("RUSTFLAGS")
        .output()
        .expect("run cargo");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "downstream run failed:\n{stdout}\n{stderr}"
    );
    assert!(
        stdout.contains("act_batch equals act for 3 rows"),
        "{stdout}"
    );
    assert!(
        stdout.contains("downstream ok: two-knob policy"),
        "{stdout}"
    );
}
