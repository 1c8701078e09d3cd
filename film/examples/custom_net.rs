//! A custom conditioned network from `film` layers, trained on a small supervised task, saved,
//! loaded and checked.
//!
//! The task: a joint controller whose gain is a knob. Input `x = (e, de)`, a position error
//! and its rate in `[-1, 1]`; knob `k`, the stiffness in `[0.5, 4.0]`; target command
//! `u = tanh(k * (e + 0.3 de))`. One network serves every stiffness: FiLM* (the encoded knob
//! concatenated to the input and modulating the first hidden layer).
//!
//! ```text
//! h1 = FiLM(relu(fc1([x, c(k)])), c(k)),  h2 = relu(fc2(h1)),  u = out(h2)
//! ```
//!
//! `film` layers take the *encoded* knob `c(k)` (the range mapped to `[-1, 1]` by
//! [`ContinuousEncoder`]); the network encodes the raw value itself. Save and load use
//! candle's safetensors plus the config as JSON; `ucnc-policies` (`save_net`, `load_net`,
//! `CandleDeploy`) puts both in one file and deploys the network.
//!
//! `cargo run --release -p ucnc-film --example custom_net`

use std::collections::HashMap;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use ucnc_film::{
    film_star, CondRange, ConditionedModule, ContinuousEncoder, FilmConfig, FilmStar, SeededVarMap,
};

/// Sizes and knob range: everything needed to rebuild the network around saved weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct NetConfig {
    /// Input length (2: error and error rate).
    input: usize,
    /// Hidden width.
    width: usize,
    /// Declared knob range (stiffness).
    knob: CondRange,
}

/// The conditioned network; tensors `fc1.*`, `film.generator.out.*`, `fc2.*`, `out.*`.
struct StiffnessNet {
    enc: ContinuousEncoder,
    trunk: FilmStar<candle_nn::Sequential>,
    fc2: candle_nn::Linear,
    out: candle_nn::Linear,
}

impl StiffnessNet {
    /// Creates (fresh `SeededVarMap`) or loads (a file's tensors) the network: one
    /// constructor for both, as in candle-nn.
    fn new(cfg: &NetConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let wrap = candle_core::Error::wrap;
        let fc1 = candle_nn::linear(cfg.input + 1, cfg.width, vb.pp("fc1"))?;
        let pre = candle_nn::seq().add(fc1).add_fn(|x| x.relu());
        Ok(Self {
            enc: ContinuousEncoder::new(&[cfg.knob]).map_err(wrap)?,
            trunk: film_star(pre, FilmConfig::new(cfg.width, 1), vb.pp("film"))?,
            fc2: candle_nn::linear(cfg.width, cfg.width, vb.pp("fc2"))?,
            out: candle_nn::linear(cfg.width, 1, vb.pp("out"))?,
        })
    }

    /// # Shapes
    /// `x: (b, input)`, raw knob `k: (b, 1)` -> `(b, 1)`
    fn forward(&self, x: &Tensor, k: &Tensor) -> candle_core::Result<Tensor> {
        let c = self.enc.encode(k)?;
        let h1 = self.trunk.forward_cond(x, &c)?;
        let h2 = self.fc2.forward(&h1)?.relu()?;
        self.out.forward(&h2)
    }
}

/// `n` samples: inputs `(n, 2)`, knobs `(n, 1)`, targets `(n, 1)`.
fn batch(rng: &mut ChaCha8Rng, n: usize, knob: CondRange) -> candle_core::Result<[Tensor; 3]> {
    let mut x = Vec::with_capacity(2 * n);
    let (mut k, mut u) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for _ in 0..n {
        let (e, de): (f32, f32) = (rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0));
        let s: f32 = rng.gen_range(knob.lo..knob.hi);
        x.extend([e, de]);
        k.push(s);
        u.push(target(e, de, s));
    }
    let dev = &Device::Cpu;
    Ok([
        Tensor::from_vec(x, (n, 2), dev)?,
        Tensor::from_vec(k, (n, 1), dev)?,
        Tensor::from_vec(u, (n, 1), dev)?,
    ])
}

/// The command the network learns: `tanh(k (e + 0.3 de))`.
fn target(e: f32, de: f32, k: f32) -> f32 {
    (k * (e + 0.3 * de)).tanh()
}

fn mse(a: &Tensor, b: &Tensor) -> candle_core::Result<f32> {
    (a - b)?.sqr()?.mean_all()?.to_scalar::<f32>()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let t0 = std::time::Instant::now();
    let cfg = NetConfig {
        input: 2,
        width: 32,
        knob: CondRange::new(0.5, 4.0),
    };
    let vars = SeededVarMap::new(7);
    let net = StiffnessNet::new(&cfg, vars.var_builder(DType::F32, &Device::Cpu))?;
    let params = ParamsAdamW {
        lr: 3e-3,
        weight_decay: 0.0,
        ..Default::default()
    };
    let mut opt = AdamW::new(vars.vars().into_iter().map(|(_, v)| v).collect(), params)?;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let [xt, kt, ut] = batch(&mut rng, 4096, cfg.knob)?;
    let baseline = mse(&ut.zeros_like()?, &ut)?;
    let steps = 3000;
    for step in 1..=steps {
        let [x, k, u] = batch(&mut rng, 256, cfg.knob)?;
        let loss = (net.forward(&x, &k)? - &u)?.sqr()?.mean_all()?;
        opt.backward_step(&loss)?;
        if step % 1000 == 0 {
            let test = mse(&net.forward(&xt, &kt)?, &ut)?;
            println!("step {step:4}: test MSE {test:.5}");
        }
    }
    let test = mse(&net.forward(&xt, &kt)?, &ut)?;
    println!("test MSE {test:.5} (predicting 0: {baseline:.4})");

    // Save: the variables (candle safetensors) and the config (JSON).
    let dir = std::env::temp_dir().join(format!("custom_net_{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let weights = dir.join("net.safetensors");
    let tensors: HashMap<String, Tensor> = vars
        .vars()
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().clone()))
        .collect();
    candle_core::safetensors::save(&tensors, &weights)?;
    std::fs::write(dir.join("net.json"), serde_json::to_string(&cfg)?)?;

    // Load: the config, then the same constructor over the file's tensors.
    let cfg2: NetConfig = serde_json::from_str(&std::fs::read_to_string(dir.join("net.json"))?)?;
    let loaded = candle_core::safetensors::load(&weights, &Device::Cpu)?;
    let back = StiffnessNet::new(
        &cfg2,
        VarBuilder::from_tensors(loaded, DType::F32, &Device::Cpu),
    )?;
    let diff = (net.forward(&xt, &kt)? - back.forward(&xt, &kt)?)?
        .abs()?
        .max_all()?
        .to_scalar::<f32>()?;
    std::fs::remove_dir_all(&dir)?;
    if diff != 0.0 || cfg2 != cfg {
        return Err(format!("the loaded network differs from the trained one by {diff}").into());
    }

    // The knob: the command for the same error (e = 0.2, de = 0) at three stiffnesses.
    let mut line = String::from("knob effect, u(e = 0.2) at stiffness");
    for k in [0.5f32, 2.25, 4.0] {
        let x = Tensor::new(&[[0.2f32, 0.0]], &Device::Cpu)?;
        let kk = Tensor::new(&[[k]], &Device::Cpu)?;
        let u = back.forward(&x, &kk)?.flatten_all()?.to_vec1::<f32>()?[0];
        line += &format!(" {k}: {u:.3} (true {:.3});", target(0.2, 0.0, k));
    }
    println!("{line}");
    println!(
        "saved, loaded and checked: loaded network equals the trained one (max |diff| {diff}), \
         test MSE {test:.5} vs {baseline:.4} for predicting 0, {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
