//! The `quadsim-replay` binary (moved here from `quadsim`, so the simulator library needs no
//! CLI dependency): end to end, and its refusals (issue 15).

use quadsim::QuadParams;
use std::process::Command;

/// Runs the binary with `args`.
fn run_replay(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_quadsim-replay"))
        .args(args)
        .output()
        .expect("run quadsim-replay")
}

/// Runs the binary on `input` into `output`, with `--params params` when given.
fn replay(
    params: Option<&std::path::Path>,
    input: &std::path::Path,
    output: &std::path::Path,
) -> std::process::Output {
    let mut args = Vec::new();
    if let Some(p) = params {
        args.extend(["--params", p.to_str().unwrap()]);
    }
    args.extend([
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
    ]);
    run_replay(&args)
}

fn hover_csv(w: f64, t_end: f64) -> String {
    format!("t,omega1,omega2,omega3,omega4\n0,{w},{w},{w},{w}\n{t_end},{w},{w},{w},{w}\n")
}

#[test]
fn replay_binary_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("cmds.csv");
    let output = dir.path().join("states.csv");
    let params = dir.path().join("p.toml");
    std::fs::write(
        &params,
        "[initial]\nposition = [0.0, 0.0, 10.0]\nmotor_speeds = [150.0, 150.0, 150.0, 150.0]\n",
    )
    .unwrap();
    std::fs::write(&input, "t,omega1,omega2,omega3,omega4\n0,150,150,150,150\n0.1,150,150,150,150\n0.2,150,150,150,150\n").unwrap();
    let st = replay(Some(&params), &input, &output);
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let text = std::fs::read_to_string(&output).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        "t,px,py,pz,qw,qx,qy,qz,vx,vy,vz,wx,wy,wz,o1,o2,o3,o4"
    );
    assert_eq!(lines.len(), 4);
    let z: f64 = lines[3].split(',').nth(3).unwrap().parse().unwrap();
    assert!(z < 10.0 && z > 9.7, "fell to {z}");
    // malformed input: non-zero exit, message names the line
    std::fs::write(
        &input,
        "t,omega1,omega2,omega3,omega4\n0,150,150,150,150\n0.1,150,oops,150,150\n",
    )
    .unwrap();
    let st = replay(None, &input, &output);
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("line 3"), "{err}");
    // bad params file
    std::fs::write(&params, "mass = -2.0\n").unwrap();
    let st = replay(Some(&params), &input, &output);
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("mass"));
}

/// `--output` equal to `--input` overwrote the input. It is refused and the input is intact;
/// `--dt 0.1` exits non-zero with the bound.
#[test]
fn replay_binary_refuses_output_equal_to_input_and_unstable_dt() {
    let dir = tempfile::tempdir().expect("temp dir");
    let input = dir.path().join("cmds.csv");
    let text = hover_csv(QuadParams::default().hover_motor_speed(), 0.1);
    std::fs::write(&input, &text).expect("write");
    let same = dir.path().join(".").join("cmds.csv");
    let st = run_replay(&[
        "--input",
        input.to_str().unwrap(),
        "--output",
        same.to_str().unwrap(),
    ]);
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("is the input file"));
    assert_eq!(std::fs::read_to_string(&input).expect("read"), text);
    let out = dir.path().join("states.csv");
    let st = run_replay(&[
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--dt",
        "0.1",
    ]);
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("too large"));
    assert!(!out.exists(), "nothing is written on failure");
}
