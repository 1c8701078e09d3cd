#![no_std]
#![doc = include_str!("../README.md")]
//! # The forward
//!
//! Notation: `n = obs_dim`, `a = action_dim`, `w = hidden`, `d` the number of knobs
//! (`conditioning.ranges`), `K_i = conditioning.bins[i]`, `K = sum K_i`, `H = prod K_i`.
//! A linear layer `L` with tensors `L.weight (out, in)` and `L.bias (out,)` computes
//! `L(u) = L.weight @ u + L.bias` (`out` values); `f` is the activation of
//! `config.activation` (`leaky_relu` `max(x, s x)`, `relu`, `tanh`, `identity`); `[u, v]` is
//! concatenation. All arithmetic is `f32`.
//!
//! Inputs: `o (n,)` the raw observation, `z (d,)` the raw knob values in physical units.
//!
//! 1. Normalizer: `x = (o - obs_norm.mean) / obs_norm.std`, `obs_norm.mean (n,)`,
//!    `obs_norm.std (n,)`, `x (n,)`.
//! 2. Encodings of `z`, from the trained ranges `[lo_i, hi_i]` read on the scale `w_i`
//!    ([`Warp`]: `w(x) = x`, or `ln(x - shift)` floored at `ln((lo - shift) / 100)`):
//!    - continuous `c(z)_i = w_i(z_i) * s_i + t_i`, `s_i = 2 / (w_i(hi_i) - w_i(lo_i))`,
//!      `t_i = -w_i(lo_i) * s_i - 1` (the range onto `[-1, 1]`), `c (d,)`;
//!    - one-hot `h(z)`: bin `k_i = min(floor((w_i(z_i) - w_i(lo_i)) / (w_i(hi_i) - w_i(lo_i)) * K_i), K_i - 1)`
//!      (negative and NaN to 0), one-hot over `K_i`, concatenated, `h (K,)`;
//!    - joint bin (multihead) `j = sum_i k_i * prod_{i' > i} K_{i'}`.
//!    `e = c(z)` for `fixed` and the `-c` architectures, `h(z)` for the `-d` ones.
//! 3. The network:
//!
//! | architecture | forward | tensors |
//! |---|---|---|
//! | `fixed` | `m = out(f(fc2(f(fc1(x)))))` | `fc1 (w, n)`, `fc2 (w, w)`, `out (a, w)` |
//! | `naive-c`, `naive-d` | `m = out(f(fc2(f(fc1([x, e])))))` | `fc1 (w, n + d)` or `(w, n + K)`, `fc2 (w, w)`, `out (a, w)` |
//! | `multihead-d` | `t = f(fc2(f(fc1(x))))`, `m = heads.weight[j] @ t + heads.bias[j]` | `fc1 (w, n)`, `fc2 (w, w)`, `heads.weight (H, a, w)`, `heads.bias (H, a)` |
//! | `film-c` | `h1 = f(fc1(x))`, `g = G(e)`, `h1' = (1 + g[..w]) * h1 + g[w..]`, `m = out(f(fc2(h1')))` | `fc1 (w, n)`, `film.generator.out (2w, d)`, `fc2 (w, w)`, `out (a, w)` |
//! | `film*-c`, `film*-d` | as `film-c` with `h1 = f(fc1([x, e]))` | `fc1 (w, n + d)` or `(w, n + K)`, `film.generator.out (2w, d or K)`, `fc2 (w, w)`, `out (a, w)` |
//!
//! (`fc1 (w, n)` means `fc1.weight (w, n)` and `fc1.bias (w,)`.) The FiLM generator `G` is
//! `film.generator.out` for `{"kind":"linear"}`; for
//! `{"kind":"mlp","hidden":u,"hidden_layers":L,"activation":..}` it is
//! `G = out(f_g(hidden{L-1}(... f_g(hidden0(e)))))` with `film.generator.hidden0 (u, d or K)`
//! and `film.generator.hidden{i} (u, u)`.
//!
//! 4. The mean action is `m (a,)` ([`Policy::mean`]); [`Policy::act`] checks the inputs,
//!    handles out-of-range knobs ([`OutOfRange`]) and clamps `m` to the action bounds.
//!
//! A file also holds `log_std (a,)` (and `log_std_cond (a, enc)` for a conditioned log-std):
//! the exploration noise of training, checked for shape and otherwise unused here.
//!
//! # Exactness
//!
//! Each layer runs one of three kernels ([`Kernel`]); with the portable one the products are
//! added in input order starting from the bias, with one rounding per operation (Rust never
//! fuses a multiply and an add), so a Cortex-M4F and an x86-64 host compute the same bits.
//! The AVX-512 / AVX2 kernels of a host use fused multiply-adds and split sums: other bits,
//! within about `1e-6` relative. `ln` and `tanh` come from std or `libm` (see the `std`
//! feature). `ucnc-policies`' `DeployPolicy` is a wrapper over this forward.

#[cfg(feature = "std")]
extern crate std;

extern crate alloc;

mod config;
mod error;
pub mod governor;
mod kernels;
pub mod limits;
pub mod math;
mod policy;

pub use config::{
    Activation, Architecture, CondRange, ConditioningSpec, Encoding, GeneratorConfig, LogStdMode,
    PolicyConfig, Warp, Wiring,
};
pub use error::{Error, Result};
pub use governor::SlewLimit;
pub use kernels::Kernel;
pub use limits::{
    MAX_ACTION_DIM, MAX_BINS, MAX_COND_DIM, MAX_HEADS, MAX_OBS_DIM, MAX_PARAMS, MAX_WIDTH,
};
pub use policy::{
    OutOfRange, Policy, TensorData, TensorRef, DEFAULT_ACTION_BOUNDS, FORMAT, LOG_STD,
    LOG_STD_COND, OBS_NORM_MEAN, OBS_NORM_STD,
};
