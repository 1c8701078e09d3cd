//! The forward on a Cortex-M4F computes the host's bits: builds the firmware example
//! (`deploy/firmware`, thumbv7em-none-eabihf), boots it in `qemu-system-arm -machine
//! mps2-an386`, parses the actions it prints over semihosting and compares them **bit for
//! bit** with this crate's forward on the host on the same inputs (`firmware/src/inputs.rs`,
//! shared), with the portable kernel (the AVX kernels round differently; see the crate docs):
//! the checked `act` and the raw `mean` of 16 rows (knobs at the range's ends, inside and
//! outside), the error messages of the inputs `act` refuses, and the knob a `SlewLimit`
//! flies at each step of `inputs::SLEW_ASKED`.
//!
//! Bit equality holds because the portable kernel's operations are the same IEEE-754 `f32`
//! operations in the same order on both machines, the `tanh` of the shipped default's MLP FiLM
//! generator is made of such operations too (`ucnc_deploy::math::tanh`), and the default's
//! linear knob calls no `ln` (which comes from std on the host and from `libm` on the MCU).
//!
//! Skips, printing why, where the `thumbv7em-none-eabihf` standard library (`rustup target
//! add thumbv7em-none-eabihf`) or `qemu-system-arm` (Debian: `apt-get install
//! qemu-system-arm`) is missing. The firmware is built with `cargo build --release --locked`
//! in its folder (its dependencies come from crates.io) into `target/firmware`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ucnc_deploy::{Kernel, OutOfRange, Policy, SlewLimit};

mod inputs {
    include!("../firmware/src/inputs.rs");
}

static POLICY: &[u8] = include_bytes!("../../racing/assets/default/policy.safetensors");

const TARGET: &str = "thumbv7em-none-eabihf";

fn firmware_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware")
}

/// Why the test cannot run here, if it cannot.
fn missing_tools() -> Option<String> {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let sysroot = Command::new(&rustc)
        .args(["--print", "sysroot"])
        .current_dir(firmware_dir())
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| PathBuf::from(String::from_utf8_lossy(&o.stdout).trim()));
    match sysroot {
        Some(s) if s.join("lib/rustlib").join(TARGET).exists() => {}
        Some(s) => {
            return Some(format!(
                "the {TARGET} standard library is not installed in {} (rustup target add {TARGET})",
                s.display()
            ))
        }
        None => return Some(format!("`{rustc} --print sysroot` failed")),
    }
    let qemu = Command::new("qemu-system-arm")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
    if !matches!(qemu, Ok(s) if s.success()) {
        return Some("qemu-system-arm not found (apt-get install qemu-system-arm)".into());
    }
    None
}

/// Builds the firmware and returns its ELF.
fn build_firmware() -> PathBuf {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.args(["build", "--release", "--locked"])
        .current_dir(firmware_dir());
    // the host build's settings must not leak into the MCU build: its target, linker script
    // and target folder come from firmware/.cargo/config.toml
    for var in [
        "RUSTFLAGS",
        "CARGO_ENCODED_RUSTFLAGS",
        "CARGO_BUILD_RUSTFLAGS",
        "CARGO_BUILD_TARGET",
        "CARGO_TARGET_DIR",
        "CARGO_BUILD_TARGET_DIR",
    ] {
        cmd.env_remove(var);
    }
    let out = cmd.output().expect("run cargo for the firmware");
    assert!(
        out.status.success(),
        "firmware build failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let elf = firmware_dir()
        .join("../../target/firmware")
        .join(TARGET)
        .join("release/ucnc-deploy-firmware");
    assert!(elf.exists(), "no firmware at {}", elf.display());
    elf
}

/// Boots `elf` in QEMU and returns what it printed (QEMU exits through semihosting; killed
/// after `limit`).
fn run_in_qemu(elf: &Path, limit: Duration) -> String {
    let mut child = Command::new("qemu-system-arm")
        .args([
            "-machine",
            "mps2-an386",
            "-nographic",
            "-monitor",
            "none",
            "-serial",
            "none",
            "-semihosting-config",
            "enable=on,target=native",
            "-kernel",
        ])
        .arg(elf)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start qemu-system-arm");
    let start = Instant::now();
    loop {
        if child.try_wait().expect("wait for qemu").is_some() {
            break;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().expect("qemu output");
            panic!(
                "qemu did not exit within {limit:?}; it printed:\n{}",
                String::from_utf8_lossy(&out.stdout)
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().expect("qemu output");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "the firmware exited with {:?}:\n{text}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

fn hex(s: &str) -> u32 {
    u32::from_str_radix(s, 16).unwrap_or_else(|e| panic!("`{s}` is not hex bits: {e}"))
}

/// The lines the firmware must print, computed on the host.
struct Expected {
    rows: Vec<(u32, [u32; 4], [u32; 4])>,
    errors: Vec<String>,
    slew: String,
}

fn host_forward() -> Expected {
    let mut p = Policy::from_bytes(POLICY).expect("policy");
    p.set_kernel(Kernel::Portable).expect("portable kernel");
    let (mean, std) = p.obs_normalizer();
    let (mean, std) = (mean.to_vec(), std.to_vec());
    let n = p.obs_dim();
    let obs: Vec<Vec<f32>> = (0..inputs::ROWS)
        .map(|r| {
            (0..n)
                .map(|i| inputs::observation(r, i, mean[i], std[i]))
                .collect()
        })
        .collect();
    let mut rows = Vec::new();
    for (o, &z) in obs.iter().zip(&inputs::KNOBS) {
        let (mut a, mut m) = ([0f32; 4], [0f32; 4]);
        p.act(o, &[z], &mut a).expect("act");
        p.mean(o, &[z], &mut m).expect("mean");
        rows.push((z.to_bits(), a.map(f32::to_bits), m.map(f32::to_bits)));
    }
    let mut a = [0f32; 4];
    let mut nan_obs = obs[0].clone();
    nan_obs[5] = f32::NAN;
    let err = |r: ucnc_deploy::Result<()>| r.expect_err("refused").to_string();
    let mut errors = vec![
        format!(
            "err nan-observation: {}",
            err(p.act(&nan_obs, &[3.0], &mut a))
        ),
        format!(
            "err infinite-knob: {}",
            err(p.act(&obs[0], &[f32::INFINITY], &mut a))
        ),
        format!(
            "err short-observation: {}",
            err(p.act(&obs[0][..n - 1], &[3.0], &mut a))
        ),
        format!(
            "err two-knobs: {}",
            err(p.act(&obs[0], &[3.0, 3.0], &mut a))
        ),
    ];
    p.set_out_of_range(OutOfRange::Error);
    errors.push(format!(
        "err knob-out-of-range: {}",
        err(p.act(&obs[0], &[5.0], &mut a))
    ));
    let mut limit = SlewLimit::symmetric(inputs::SLEW_RATE).expect("slew limit");
    let mut flown = [0u32; inputs::SLEW_ASKED.len()];
    for (k, (&asked, f)) in inputs::SLEW_ASKED.iter().zip(flown.iter_mut()).enumerate() {
        *f = limit.apply(k as f64 * inputs::SLEW_DT_S, asked).to_bits();
    }
    // the ramp itself, by hand: 0.02 per step from 4.5 toward 1.6
    assert!((f32::from_bits(flown[5]) - 4.4).abs() < 1e-5, "{flown:?}");
    let slew = format!("slew {flown:08x?}");
    Expected { rows, errors, slew }
}

#[test]
fn firmware_in_qemu_computes_the_hosts_bits() {
    if let Some(why) = missing_tools() {
        eprintln!("skipping the QEMU test: {why}");
        return;
    }
    let elf = build_firmware();
    let out = run_in_qemu(&elf, Duration::from_secs(120));
    let want = host_forward();
    let lines: Vec<&str> = out.lines().collect();
    let tagged = |tag: &str| -> Vec<&str> {
        lines
            .iter()
            .copied()
            .filter(|l| l.starts_with(tag))
            .collect()
    };
    assert!(
        lines.first().is_some_and(|l| l
            .starts_with("ucnc-deploy firmware: film*-c obs 46 knobs 1 actions 4 kernel Portable")),
        "unexpected header:\n{out}"
    );
    let rows = tagged("row ");
    assert_eq!(rows.len(), inputs::ROWS, "row count:\n{out}");
    for (r, (line, (knob, act, mean))) in rows.iter().zip(&want.rows).enumerate() {
        let bits = line.split(" | ").next().expect("bits part");
        let f: Vec<&str> = bits.split_whitespace().collect();
        // row r knob K act a0 a1 a2 a3 mean m0 m1 m2 m3
        assert_eq!(f.len(), 14, "row {r}: {line}");
        assert_eq!(
            (f[0], f[2], f[4], f[9]),
            ("row", "knob", "act", "mean"),
            "{line}"
        );
        assert_eq!(f[1].parse::<usize>().ok(), Some(r), "{line}");
        assert_eq!(hex(f[3]), *knob, "row {r}: knob bits");
        let got_act: Vec<u32> = f[5..9].iter().map(|s| hex(s)).collect();
        let got_mean: Vec<u32> = f[10..14].iter().map(|s| hex(s)).collect();
        assert_eq!(
            got_act, act,
            "row {r}: act on the MCU vs the host (bits)\n{line}"
        );
        assert_eq!(
            got_mean, mean,
            "row {r}: mean on the MCU vs the host (bits)\n{line}"
        );
    }
    let errors = tagged("err ");
    assert_eq!(errors, want.errors, "refused inputs:\n{out}");
    assert_eq!(
        tagged("slew "),
        vec![want.slew.as_str()],
        "the knob governor on the MCU vs the host (bits)"
    );
    assert_eq!(lines.last().copied(), Some("done"), "{out}");
    eprintln!(
        "QEMU mps2-an386: {} rows x (act, mean) x 4 actions and {} steps of the knob governor \
         bit-identical to the host",
        inputs::ROWS,
        inputs::SLEW_ASKED.len()
    );
}
