//! `DeployPolicy::act` is reproducible to the bit: its outputs on fixed inputs equal those
//! recorded in `tests/data/deploy_bits.txt`, for every matrix kernel this CPU has.
//!
//! The fixture was recorded with the implementation of `DeployPolicy` that predates the
//! `ucnc-deploy` crate (the forward in `policies` itself, issue 35), before `DeployPolicy`
//! became a wrapper over `ucnc_deploy::Policy`; this test is what shows the switch changed no
//! bit. Cases: four shipped policies (`racing/assets/{exp3,robust,view,twr-view}`,
//! 2048 rows each: observations `mean + std * u` with `u` in `[-3, 3)`, knobs in their trained
//! ranges, the ends included) and synthetic policies of all seven architectures (randomized
//! weights and normalizer, 512 rows each), with MLP FiLM generators, `tanh`, `relu` and a
//! log-warped knob among them. Each line holds a 64-bit FNV-1a hash of all the rows' output
//! bits and the bits of the first rows in hex. Every row is also checked against the candle
//! forward `Policy::mean` (within `1e-5` relative to the largest magnitude of the row, or 1:
//! the two differ only in summation order; the largest differences seen when recording were
//! 1.13e-6 on the shipped policies and 7.0e-6 on the synthetic ones, so `1e-6` would be too
//! tight).
//!
//! Session 28 re-recorded the one case with a tanh (`synthetic/film*-d-mlp-tanh`) when the
//! forward's tanh became `ucnc_deploy::math::tanh` (the same bits on every target); every other
//! line stayed as it was.
//!
//! Re-recording (only where the function is meant to change):
//! `UCNC_RECORD_DEPLOY_BITS=1 cargo test --release -p ucnc-policies --test deploy_bits`.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use common::{randomize, small_cfg};
use ucnc_policies::{
    Activation, Architecture, ConditionedPolicy, DeployPolicy, GeneratorConfig, Kernel, Policy,
    Warp,
};

const KERNELS: [Kernel; 3] = [Kernel::Avx512, Kernel::Avx2, Kernel::Portable];
/// How many rows' bits the fixture spells out (the rest are in the hash).
const SHOWN_ROWS: usize = 2;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/deploy_bits.txt")
}

fn shipped(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../racing/assets")
        .join(name)
        .join("policy.safetensors")
}

/// A deterministic generator of `f32` in `[0, 1)` (64-bit LCG, high 24 bits).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// `rows` inputs for `p`: observations around its normalizer, knobs in their ranges (row 0 at
/// every `lo`, row 1 at every `hi`).
fn inputs(p: &Policy, rows: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let cfg = p.config();
    let (n, d) = (cfg.obs_dim, cfg.cond_dim());
    let norm = p.core().normalizer();
    let mut g = Lcg(seed);
    let mut obs = Vec::with_capacity(rows * n);
    let mut cond = Vec::with_capacity(rows * d);
    for r in 0..rows {
        for i in 0..n {
            obs.push(norm.mean()[i] + norm.std()[i] * (6.0 * g.next() - 3.0));
        }
        for range in &cfg.conditioning.ranges {
            cond.push(match r {
                0 => range.lo,
                1 => range.hi,
                _ => range.lo + (range.hi - range.lo) * g.next(),
            });
        }
    }
    (obs, cond)
}

fn fnv1a(bits: &[u32]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bits {
        for byte in b.to_le_bytes() {
            h ^= u64::from(byte);
            h = h.wrapping_mul(0x100000001b3);
        }
    }
    h
}

/// The test's cases: a name, the policy, the row count and the input seed.
fn cases() -> Vec<(String, Policy, usize, u64)> {
    let mut out = Vec::new();
    for (i, name) in ["exp3", "robust", "view", "twr-view"].iter().enumerate() {
        let path = shipped(name);
        if !path.exists() {
            eprintln!(
                "skipping the shipped policy {name}: {} not found",
                path.display()
            );
            continue;
        }
        let p = Policy::load(&path).expect("shipped policy loads");
        out.push((format!("shipped/{name}"), p, 2048, 1000 + i as u64));
    }
    let mut synth = |name: String, cfg: ucnc_policies::PolicyConfig, seed: u64| {
        let mut p = Policy::new(&cfg, seed).expect("policy");
        randomize(&mut p, seed, cfg.obs_dim).expect("randomize");
        out.push((name, p, 512, 2000 + seed));
    };
    for (i, arch) in Architecture::ALL.into_iter().enumerate() {
        synth(format!("synthetic/{arch}"), small_cfg(arch, 37), i as u64);
    }
    let mut c = small_cfg(Architecture::FilmStarD, 20);
    c.film_generator = GeneratorConfig::Mlp {
        hidden: 11,
        hidden_layers: 2,
        activation: Activation::Tanh,
    };
    c.activation = Activation::Tanh;
    synth("synthetic/film*-d-mlp-tanh".into(), c, 11);
    let mut c = small_cfg(Architecture::FilmC, 130);
    c.conditioning.ranges[0].warp = Warp::Log { shift: 1.0 };
    c.film_generator = GeneratorConfig::Mlp {
        hidden: 9,
        hidden_layers: 1,
        activation: Activation::Relu,
    };
    synth("synthetic/film-c-log-mlp-130".into(), c, 12);
    let mut c = small_cfg(Architecture::NaiveC, 64);
    c.conditioning.ranges[0].warp = Warp::Log { shift: 1.0 };
    c.activation = Activation::Relu;
    synth("synthetic/naive-c-log-relu".into(), c, 13);
    let mut c = small_cfg(Architecture::MultiheadD, 16);
    c.conditioning.ranges[0].warp = Warp::Log { shift: 1.0 };
    synth("synthetic/multihead-d-log".into(), c, 14);
    out
}

/// `(name kernel) -> (rows, hash, shown rows' bits)` of the fixture.
type Fixture = BTreeMap<(String, String), (usize, u64, Vec<u32>)>;

fn read_fixture() -> Fixture {
    let text = std::fs::read_to_string(fixture()).expect("fixture tests/data/deploy_bits.txt");
    let mut m = BTreeMap::new();
    for line in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
    {
        let f: Vec<&str> = line.split_whitespace().collect();
        let rows = f[2].parse().expect("rows");
        let hash = u64::from_str_radix(f[3], 16).expect("hash");
        let shown = f[4..]
            .iter()
            .map(|s| u32::from_str_radix(s, 16).expect("bits"))
            .collect();
        m.insert((f[0].to_string(), f[1].to_string()), (rows, hash, shown));
    }
    m
}

#[test]
fn deploy_outputs_match_the_recorded_bits() {
    let record = std::env::var_os("UCNC_RECORD_DEPLOY_BITS").is_some();
    let expected = if record {
        Fixture::new()
    } else {
        read_fixture()
    };
    let mut lines = vec![
        "# DeployPolicy::act output bits on fixed inputs (see tests/deploy_bits.rs):".to_string(),
        "# case kernel rows fnv1a64-of-all-output-bits bits-of-the-first-rows...".to_string(),
    ];
    let mut checked = 0;
    let mut worst_vs_candle = 0f32;
    for (name, p, rows, seed) in cases() {
        let mut worst_case = 0f32;
        let (obs, cond) = inputs(&p, rows, seed);
        let cfg = p.config();
        let (n, d, a) = (cfg.obs_dim, cfg.cond_dim(), cfg.action_dim);
        let ot = Tensor::from_slice(&obs, (rows, n), &Device::Cpu).expect("obs tensor");
        let zt = Tensor::from_slice(&cond, (rows, d), &Device::Cpu).expect("cond tensor");
        let want = p
            .mean(&ot, &zt)
            .and_then(|m| m.flatten_all()?.to_vec1::<f32>())
            .expect("candle mean");
        let mut dp = DeployPolicy::from_policy(&p).expect("deploy");
        for kernel in KERNELS {
            if dp.set_kernel(kernel).is_err() {
                eprintln!("{name}: this CPU has no {kernel:?} kernel, not checked");
                continue;
            }
            let mut got = vec![0f32; rows * a];
            for r in 0..rows {
                dp.act(
                    &obs[r * n..(r + 1) * n],
                    &cond[r * d..(r + 1) * d],
                    &mut got[r * a..(r + 1) * a],
                )
                .expect("act");
            }
            for (r, (g, w)) in got.chunks(a).zip(want.chunks(a)).enumerate() {
                let scale = w.iter().fold(1f32, |m, x| m.max(x.abs()));
                for (x, y) in g.iter().zip(w) {
                    let e = (x - y).abs() / scale;
                    worst_case = worst_case.max(e);
                    assert!(
                        e <= 1e-5,
                        "{name} {kernel:?} row {r}: deploy {g:?} vs candle {w:?}"
                    );
                }
            }
            let bits: Vec<u32> = got.iter().map(|x| x.to_bits()).collect();
            let hash = fnv1a(&bits);
            let shown = &bits[..SHOWN_ROWS * a];
            let k = format!("{kernel:?}");
            lines.push(format!(
                "{name} {k} {rows} {hash:016x} {}",
                shown
                    .iter()
                    .map(|b| format!("{b:08x}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            ));
            if record {
                continue;
            }
            let Some((e_rows, e_hash, e_shown)) = expected.get(&(name.clone(), k.clone())) else {
                eprintln!("{name} {k}: not in the fixture (recorded on a CPU without it)");
                continue;
            };
            assert_eq!(*e_rows, rows, "{name} {k}: row count");
            assert_eq!(
                e_shown.as_slice(),
                shown,
                "{name} {k}: the first rows' bits changed"
            );
            assert_eq!(
                *e_hash, hash,
                "{name} {k}: the output bits changed (hash of all rows)"
            );
            checked += 1;
        }
        eprintln!("{name}: largest |deploy - candle| / max(1, |candle|) {worst_case:.2e}");
        worst_vs_candle = worst_vs_candle.max(worst_case);
    }
    eprintln!("largest |deploy - candle| / max(1, |candle|) over all rows: {worst_vs_candle:.3e}");
    if record {
        lines.push(String::new());
        std::fs::create_dir_all(fixture().parent().expect("parent")).expect("mkdir");
        std::fs::write(fixture(), lines.join("\n")).expect("write fixture");
        eprintln!("recorded {}", fixture().display());
    } else {
        assert!(checked > 0, "no case was checked against the fixture");
        eprintln!("{checked} (case, kernel) pairs bit-identical to the fixture");
    }
}
