//! Writes one randomized policy file per architecture plus the expected mean actions, to check
//! an independent reimplementation of the documented forward (`policies/tools/reference_forward.py`).
//!
//! Run: `cargo run --release -p ucnc-policies --example export_reference -- <out_dir>`

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use ucnc_policies::{
    Architecture, CondRange, ConditionedPolicy, ConditioningSpec, DeployPolicy, GeneratorConfig,
    Policy, PolicyConfig, Warp,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "reference_policies".into());
    std::fs::create_dir_all(&out)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2023);
    let mut cases = Vec::new();
    for (i, arch) in Architecture::ALL.into_iter().enumerate() {
        let cond = ConditioningSpec::discrete(
            // every other architecture reads the TWR on a log scale (ln(TWR - 1))
            vec![
                CondRange::new(1.6, 4.5).with_warp(if i % 2 == 1 {
                    Warp::Log { shift: 1.0 }
                } else {
                    Warp::Linear
                }),
                CondRange::new(-45.0, 45.0),
            ],
            vec![4, 3],
        );
        let cfg = PolicyConfig::new(arch, 9, 4, cond)
            .with_hidden(24)
            .with_film_generator(if i % 2 == 0 {
                GeneratorConfig::Linear
            } else {
                GeneratorConfig::Mlp {
                    hidden: 6,
                    hidden_layers: 1,
                    activation: ucnc_policies::Activation::Tanh,
                }
            });
        let mut p = Policy::new(&cfg, i as u64)?;
        for (_, v) in p.named_vars() {
            let noise: Vec<f32> = (0..v.elem_count())
                .map(|_| rng.gen_range(-0.4..0.4))
                .collect();
            v.set(&(v.as_tensor() + Tensor::from_vec(noise, v.shape(), &Device::Cpu)?)?)?;
        }
        let mean: Vec<f32> = (0..9).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let std: Vec<f32> = (0..9).map(|_| rng.gen_range(0.5..2.0)).collect();
        p.set_obs_normalizer(&mean, &std)?;
        let file = format!("{out}/{}.safetensors", arch.name().replace('*', "star"));
        p.save(&file)?;
        let mut d = DeployPolicy::from_policy(&p)?;
        for _ in 0..5 {
            let obs: Vec<f32> = (0..9).map(|_| rng.gen_range(-3.0..3.0)).collect();
            let cond = vec![rng.gen_range(1.0..5.0f32), rng.gen_range(-60.0..60.0f32)];
            let mut act = vec![0f32; 4];
            d.act(&obs, &cond, &mut act)?;
            cases.push(serde_json::json!({"file": file, "obs": obs, "cond": cond, "action": act}));
        }
    }
    std::fs::write(
        format!("{out}/cases.json"),
        serde_json::to_string_pretty(&cases)?,
    )?;
    println!("wrote {} cases to {out}/cases.json", cases.len());
    Ok(())
}
