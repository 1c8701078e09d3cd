//! Micro-benchmark of the candle ops inside a 512-wide layer at batch 4096 (prints figures).
//! Run: `cargo bench -p ucnc-policies --bench micro_ops`.
use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor};
use film::{Activation, ActivationExt, SeededVarMap};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn t<F: FnMut() -> candle_core::Result<Tensor>>(
    name: &str,
    flop: f64,
    mut f: F,
) -> candle_core::Result<()> {
    f()?;
    let n = 10;
    let s = Instant::now();
    for _ in 0..n {
        std::hint::black_box(f()?);
    }
    let dt = s.elapsed().as_secs_f64() / n as f64;
    if flop > 0.0 {
        println!(
            "{name}: {:.2} ms ({:.0} GFLOP/s)",
            dt * 1e3,
            flop / dt * 1e-9
        );
    } else {
        println!("{name}: {:.2} ms", dt * 1e3);
    }
    Ok(())
}

fn main() -> candle_core::Result<()> {
    if std::env::var("RAYON_NUM_THREADS").is_err() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    println!(
        "RAYON_NUM_THREADS={}",
        std::env::var("RAYON_NUM_THREADS").unwrap_or_default()
    );
    let m = SeededVarMap::new(0);
    let vb = m.var_builder(DType::F32, &Device::Cpu);
    let l = candle_nn::linear(512, 512, vb.pp("l"))?;
    let x = Tensor::ones((4096, 512), DType::F32, &Device::Cpu)?;
    let w = l.weight().clone();
    let flop = 2.0 * 4096.0 * 512.0 * 512.0;
    t("matmul x @ w.t() 4096x512x512", flop, || x.matmul(&w.t()?))?;
    let wt = w.t()?.contiguous()?;
    t("matmul x @ wt (contiguous) 4096x512x512", flop, || {
        x.matmul(&wt)
    })?;
    t("linear (matmul + broadcast bias)", flop, || l.forward(&x))?;
    t(
        "matmul x.t() @ g (weight grad, lhs transposed) 512x4096x512",
        flop,
        || x.t()?.matmul(&x),
    )?;
    let xt = x.t()?.contiguous()?;
    t("matmul xt (contiguous) @ g 512x4096x512", flop, || {
        xt.matmul(&x)
    })?;
    t("transpose copy 4096x512 -> contiguous", 0.0, || {
        x.t()?.contiguous()
    })?;
    let a = Activation::default();
    t("leaky_relu forward (fused op)", 0.0, || a.forward(&x))?;
    t("relu forward", 0.0, || x.relu())?;
    t("elementwise mul", 0.0, || x.mul(&x))?;
    let v = candle_core::Var::from_tensor(&x)?;
    t("leaky_relu(linear) fwd+bwd", 3.0 * flop, || {
        let y = a.forward(&l.forward(v.as_tensor())?)?.sum_all()?;
        y.backward()?;
        Ok(y)
    })?;
    Ok(())
}
