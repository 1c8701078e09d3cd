//! The `export` binary's ONNX models, run with onnxruntime (racing/tools/onnx_check.py),
//! against the deploy forward's checked act: the shipped default policy on 4,000 rows of
//! observations around its normalizer and knobs inside, at the ends of and outside the trained
//! range; then one small perturbed policy per architecture and variant (log warp, MLP FiLM
//! generator, tanh / relu, two knobs, `fixed` without knobs). Skips, saying why, where python3
//! or onnxruntime is missing. The same models also run through tract (`tract-onnx`, pure Rust,
//! never skipped).

use std::path::{Path, PathBuf};
use std::process::Command;

use policies::{
    Activation, Architecture, CondRange, ConditioningSpec, DeployPolicy, GeneratorConfig, Policy,
    PolicyConfig, Warp,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

const TOL: f32 = 1e-5;

fn onnxruntime_missing() -> Option<String> {
    match Command::new("python3")
        .args(["-c", "import onnxruntime, numpy"])
        .output()
    {
        Err(e) => Some(format!("python3 not runnable: {e}")),
        Ok(o) if !o.status.success() => Some(format!(
            "onnxruntime or numpy missing: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        )),
        Ok(_) => None,
    }
}

fn export(policy: &Path, onnx: &Path) {
    let out = Command::new(env!("CARGO_BIN_EXE_export"))
        .arg("--policy")
        .arg(policy)
        .arg("--onnx")
        .arg(onnx)
        .output()
        .expect("running export");
    assert!(
        out.status.success(),
        "export {} failed: {}",
        policy.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("wrote"));
}

fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let u: f64 = rng.gen_range(f64::EPSILON..1.0);
    let v: f64 = rng.gen();
    ((-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()) as f32
}

/// `rows` observation rows around the normalizer and knob rows covering each range, its ends
/// and values outside it.
fn inputs(p: &DeployPolicy, rows: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mean, std) = p.inner().obs_normalizer();
    let (mean, std) = (mean.to_vec(), std.to_vec());
    let ranges = p.inner().knob_ranges().to_vec();
    let mut obs = Vec::with_capacity(rows * mean.len());
    let mut cond = Vec::with_capacity(rows * ranges.len());
    for r in 0..rows {
        for (m, s) in mean.iter().zip(&std) {
            obs.push(m + s * gaussian(&mut rng));
        }
        for k in &ranges {
            let span = k.hi - k.lo;
            let z = match r % 10 {
                0 => k.lo,
                1 => k.hi,
                2 => k.lo - rng.gen_range(0.0..2.0) * span,
                3 => k.hi + rng.gen_range(0.0..2.0) * span,
                4 => [-1e6, 1e6, 0.0, -k.hi][rng.gen_range(0..4)],
                _ => rng.gen_range(k.lo..=k.hi),
            };
            cond.push(z);
        }
    }
    (obs, cond)
}

/// Random policy of `cfg`, weights perturbed (so that the output layer is not near zero as at
/// initialization) and the normalizer set off 0 / 1.
fn make_policy(dir: &Path, name: &str, cfg: &PolicyConfig, seed: u64) -> PathBuf {
    let path = dir.join(format!("{name}.safetensors"));
    Policy::new(cfg, seed)
        .expect("policy")
        .save(&path)
        .expect("save");
    let file = policies::load_tensors(&path).expect("load tensors");
    let tensors: Vec<(String, candle_core::Tensor)> = file
        .tensors
        .iter()
        .map(|(n, t)| {
            let t = match n.as_str() {
                "obs_norm.std" => t.affine(1.0, 0.7),
                "obs_norm.mean" => t.affine(1.0, 0.3),
                _ => t.affine(2.0, 0.02),
            }
            .expect("affine");
            (n.clone(), t)
        })
        .collect();
    policies::save_tensors(&path, &tensors, file.metadata.clone()).expect("save tensors");
    path
}

fn cases(dir: &Path) -> Vec<(String, PathBuf, usize)> {
    let default = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../racing/assets/default/policy.safetensors");
    let mut out = vec![("shipped default (film*-c)".to_string(), default, 4000)];
    let twr = CondRange::new(1.6, 4.5);
    let log_twr = CondRange::new(1.6, 4.5).with_warp(Warp::Log { shift: 1.0 });
    let view = CondRange::new(-45.0, 45.0);
    let cont = |r: Vec<CondRange>| ConditioningSpec::continuous(r);
    let disc = |r: Vec<CondRange>, b: Vec<usize>| ConditioningSpec::discrete(r, b);
    let mlp = GeneratorConfig::Mlp {
        hidden: 16,
        hidden_layers: 2,
        activation: Activation::Tanh,
    };
    use Architecture::*;
    let variants: Vec<(&str, PolicyConfig)> = vec![
        (
            "fixed",
            PolicyConfig::new(Fixed, 7, 3, ConditioningSpec::none()),
        ),
        (
            "fixed-knob",
            PolicyConfig::new(Fixed, 7, 3, cont(vec![twr])),
        ),
        (
            "naive-c",
            PolicyConfig::new(NaiveC, 7, 3, cont(vec![twr, view])),
        ),
        (
            "naive-d",
            PolicyConfig::new(NaiveD, 7, 3, disc(vec![twr, view], vec![5, 3])),
        ),
        (
            "multihead-d",
            PolicyConfig::new(MultiheadD, 7, 3, disc(vec![twr, view], vec![4, 3])),
        ),
        ("film-c", PolicyConfig::new(FilmC, 7, 3, cont(vec![twr]))),
        (
            "film-c-mlp-tanh",
            PolicyConfig::new(FilmC, 7, 3, cont(vec![log_twr, view]))
                .with_film_generator(mlp)
                .with_activation(Activation::Tanh),
        ),
        (
            "film*-c-log",
            PolicyConfig::new(FilmStarC, 7, 3, cont(vec![log_twr])),
        ),
        (
            "film*-d",
            PolicyConfig::new(FilmStarD, 7, 3, disc(vec![twr], vec![14])),
        ),
        (
            "film*-d-log-mlp-relu",
            PolicyConfig::new(FilmStarD, 7, 3, disc(vec![log_twr, view], vec![6, 4]))
                .with_film_generator(mlp)
                .with_activation(Activation::Relu),
        ),
        (
            "multihead-d-log",
            PolicyConfig::new(MultiheadD, 7, 3, disc(vec![log_twr], vec![7])),
        ),
    ];
    for (i, (name, cfg)) in variants.into_iter().enumerate() {
        let cfg = cfg.with_hidden(24);
        let path = make_policy(dir, &name.replace('*', "star"), &cfg, 11 + i as u64);
        out.push((name.to_string(), path, 600));
    }
    out
}

#[test]
fn onnx_models_match_the_checked_deploy_forward() {
    if let Some(why) = onnxruntime_missing() {
        println!("skipping the ONNX export check: {why}");
        return;
    }
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path();
    let cases = cases(dir);
    let mut inputs_json = Vec::new();
    let mut prepared = Vec::new();
    for (k, (name, file, rows)) in cases.iter().enumerate() {
        let onnx = dir.join(format!("model{k}.onnx"));
        export(file, &onnx);
        let p = DeployPolicy::load(file).expect("deploy policy");
        let (obs, cond) = inputs(&p, *rows, 100 + k as u64);
        inputs_json.push(json!({
            "model": onnx, "rows": rows, "obs_dim": p.obs_dim(), "cond_dim": p.cond_dim(),
            "obs": obs, "cond": cond,
        }));
        prepared.push((name, p, obs, cond, *rows));
    }
    let cases_path = dir.join("cases.json");
    let out_path = dir.join("out.json");
    std::fs::write(&cases_path, serde_json::to_vec(&inputs_json).unwrap()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../racing/tools/onnx_check.py");
    let run = Command::new("python3")
        .arg(&script)
        .arg(&cases_path)
        .arg(&out_path)
        .output()
        .expect("running racing/tools/onnx_check.py");
    let stderr = String::from_utf8_lossy(&run.stderr);
    if run.status.code() == Some(2) {
        println!("skipping the ONNX export check: {stderr}");
        return;
    }
    assert!(
        run.status.success(),
        "racing/tools/onnx_check.py failed: {stderr}"
    );
    print!("{}", String::from_utf8_lossy(&run.stdout));
    let results: Vec<Value> = serde_json::from_slice(&std::fs::read(&out_path).unwrap()).unwrap();
    assert_eq!(results.len(), prepared.len());
    let (mut total_rows, mut worst_all) = (0, 0f32);
    for ((name, mut p, obs, cond, rows), res) in prepared.into_iter().zip(results) {
        let a = p.action_dim();
        assert_eq!(res["action_dim"].as_u64(), Some(a as u64), "{name}");
        let got: Vec<f32> = res["action"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(got.len(), rows * a, "{name}");
        let (worst, clamped) = compare(&mut p, &obs, &cond, &got, &format!("onnx, {name}"));
        println!(
            "{name}: {rows} rows, max |onnx - deploy act| = {worst:.3e} ({clamped} components at the bounds)"
        );
        total_rows += rows;
        worst_all = worst_all.max(worst);
    }
    println!("all: {total_rows} rows, max |onnx - deploy act| = {worst_all:.3e}");
}

/// Checks a runtime's actions `got` (row-major, one row per `obs` / `cond` row) against the
/// deploy forward's to [`TOL`]; returns the largest difference and the number of action
/// components the deploy forward clamped to a bound.
fn compare(
    p: &mut DeployPolicy,
    obs: &[f32],
    cond: &[f32],
    got: &[f32],
    what: &str,
) -> (f32, usize) {
    let (n, d, a) = (p.obs_dim(), p.cond_dim(), p.action_dim());
    let rows = obs.len() / n;
    let mut want = vec![0f32; a];
    let (mut worst, mut clamped) = (0f32, 0);
    for r in 0..rows {
        let (o, c) = (&obs[r * n..(r + 1) * n], &cond[r * d..(r + 1) * d]);
        p.act_checked(o, c, &mut want).expect("act_checked");
        clamped += want.iter().filter(|y| y.abs() == 1.0).count();
        for (j, (&g, &w)) in got[r * a..(r + 1) * a].iter().zip(&want).enumerate() {
            let diff = (g - w).abs();
            assert!(
                diff <= TOL,
                "{what}: row {r} action {j}: runtime {g} vs deploy {w} (obs {o:?}, cond {c:?})"
            );
            worst = worst.max(diff);
        }
    }
    (worst, clamped)
}

/// The same models run by tract (a pure-Rust ONNX runtime), no Python needed.
#[test]
fn tract_runs_the_exported_models_like_the_deploy_forward() {
    use tract_onnx::prelude::*;
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path();
    let (mut total_rows, mut worst_all) = (0, 0f32);
    for (k, (name, file, rows)) in cases(dir).into_iter().enumerate() {
        let onnx = dir.join(format!("model{k}.onnx"));
        export(&file, &onnx);
        let mut p = DeployPolicy::load(&file).expect("deploy policy");
        let (n, d, a) = (p.obs_dim(), p.cond_dim(), p.action_dim());
        let (obs, cond) = inputs(&p, rows, 200 + k as u64);
        let model = tract_onnx::onnx()
            .model_for_path(&onnx)
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable())
            .unwrap_or_else(|e| panic!("{name}: tract cannot load the model: {e:?}"));
        let obs_t = Tensor::from_shape(&[rows, n], &obs).unwrap();
        let cond_t = Tensor::from_shape(&[rows, d], &cond).unwrap();
        let out = model
            .run(tvec!(obs_t.into(), cond_t.into()))
            .unwrap_or_else(|e| panic!("{name}: tract run: {e:?}"));
        let view = out[0].to_plain_array_view::<f32>().unwrap();
        assert_eq!(view.shape(), &[rows, a], "{name}");
        let got: Vec<f32> = view.iter().copied().collect();
        let (worst, _) = compare(&mut p, &obs, &cond, &got, &format!("tract, {name}"));
        println!("tract, {name}: {rows} rows, max |tract - deploy act| = {worst:.3e}");
        total_rows += rows;
        worst_all = worst_all.max(worst);
    }
    println!("tract, all: {total_rows} rows, max |tract - deploy act| = {worst_all:.3e}");
}

#[test]
fn export_refuses_bad_input_clearly() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let bad = tmp.path().join("bad.safetensors");
    std::fs::write(&bad, b"not a policy").unwrap();
    for (policy, needle) in [
        (tmp.path().join("missing"), "no policy file"),
        (bad.clone(), "not a usable policy file"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_export"))
            .arg("--policy")
            .arg(&policy)
            .arg("--onnx")
            .arg(tmp.path().join("x.onnx"))
            .env("RUST_BACKTRACE", "0")
            .output()
            .expect("running export");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{}", policy.display());
        assert!(err.contains(needle), "{}: {err}", policy.display());
        assert!(!tmp.path().join("x.onnx").exists());
    }
}
