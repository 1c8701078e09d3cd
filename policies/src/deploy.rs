//! The deployment path: a plain-Rust forward of a loaded policy.
//!
//! [`DeployPolicy`] copies the weights out of a [`Policy`] once, into padded row-major `f32`
//! buffers, and preallocates every intermediate buffer. [`DeployPolicy::act`] then computes the
//! **mean action** for one observation with no candle call and no heap allocation (checked by
//! the `deploy_alloc` test with a counting global allocator); [`DeployPolicy::act_batch`] does
//! the same for a batch of rows (e.g. several robots, or a sweep of the knob). It evaluates exactly the
//! equations of the candle forward (see [`crate::arch`]), in `f32`; results agree with candle
//! within `1e-5` (the `deploy_equivalence` property test), differences coming only from the
//! summation order inside dot products.
//!
//! What is free of dependencies is the forward ([`DeployPolicy::act`]); getting the weights in is
//! not: [`DeployPolicy::load`] reads the file with [`Policy::load`] (candle and safetensors), and
//! [`DeployPolicy::from_policy`] copies them out of candle tensors. A robot that cannot link
//! candle can read the documented tensors with its own loader (`policies/tools/reference_forward.py`
//! is one in pure Python).

use std::path::Path;

use candle_core::Tensor;
use film::{Activation, ContinuousEncoder, OneHotEncoder};

use crate::arch::Policy;
use crate::config::Architecture;
use crate::error::{PolicyError, Result};
use crate::kernels::{DenseF32, Kernel};

#[derive(Debug, Clone)]
struct FilmF32 {
    hidden: Vec<DenseF32>,
    activation: Activation,
    out: DenseF32,
}

/// A policy ready for the robot: `&[f32]` in, mean action out, no allocation per call.
///
/// ```
/// use ucnc_policies::{Architecture, CondRange, ConditioningSpec, DeployPolicy, Policy, PolicyConfig};
/// let twr = ConditioningSpec::continuous(vec![CondRange::new(1.6, 4.5)]);
/// let p = Policy::new(&PolicyConfig::new(Architecture::FilmStarC, 18, 4, twr), 0).unwrap();
/// let mut d = DeployPolicy::from_policy(&p).unwrap();
/// let mut action = [0f32; 4];
/// d.act(&[0.0; 18], &[3.0], &mut action).unwrap();
/// ```
#[derive(Debug, Clone)]
pub struct DeployPolicy {
    arch: Architecture,
    obs_dim: usize,
    cond_dim: usize,
    action_dim: usize,
    width: usize,
    activation: Activation,
    mean: Vec<f32>,
    std: Vec<f32>,
    cont: ContinuousEncoder,
    onehot: OneHotEncoder,
    concat_cond: bool,
    fc1: DenseF32,
    film: Option<FilmF32>,
    fc2: DenseF32,
    /// The mean head; `multihead-d` has one per joint bin.
    out: Vec<DenseF32>,
    kernel: Kernel,
    // scratch (padded, pads stay zero)
    xin: Vec<f32>,
    enc: Vec<f32>,
    gen_a: Vec<f32>,
    gen_b: Vec<f32>,
    gb: Vec<f32>,
    h1: Vec<f32>,
    h2: Vec<f32>,
    yout: Vec<f32>,
}

fn dense(p: &Policy, prefix: &str) -> Result<DenseF32> {
    let get = |n: &str| -> Result<Tensor> {
        let name = format!("{prefix}.{n}");
        p.tensor(&name).ok_or_else(|| PolicyError::MissingTensor {
            path: "<policy>".into(),
            name,
        })
    };
    let w = get("weight")?;
    let b = get("bias")?.flatten_all()?.to_vec1::<f32>()?;
    let dims = w.dims().to_vec();
    let (n_out, n_in) = match dims.as_slice() {
        [o, i] => (*o, *i),
        [h, o, i] => (h * o, *i),
        _ => {
            return Err(PolicyError::TensorShape {
                path: "<policy>".into(),
                name: format!("{prefix}.weight"),
                expected: vec![0, 0],
                found: dims,
                dtype: "F32".into(),
            })
        }
    };
    let w = w.flatten_all()?.to_vec1::<f32>()?;
    Ok(DenseF32::new(&w, &b, n_out, n_in))
}

impl DeployPolicy {
    /// Copies the weights, normalizer and encoders out of `p`.
    pub fn from_policy(p: &Policy) -> Result<Self> {
        let cfg = p.config();
        let arch = cfg.architecture;
        let (n, w, a) = (cfg.obs_dim, cfg.hidden, cfg.action_dim);
        let c = cfg.encoded_cond_dim();
        let concat_cond = arch.concatenates_conditioning();
        let film = if arch.has_film() {
            let mut hidden = Vec::new();
            let mut activation = Activation::Identity;
            if let film::GeneratorConfig::Mlp {
                hidden_layers,
                activation: act,
                ..
            } = cfg.film_generator
            {
                activation = act;
                for i in 0..hidden_layers {
                    hidden.push(dense(p, &format!("film.generator.hidden{i}"))?);
                }
            }
            Some(FilmF32 {
                hidden,
                activation,
                out: dense(p, "film.generator.out")?,
            })
        } else {
            None
        };
        let out = if arch == Architecture::MultiheadD {
            let wt = p
                .tensor("heads.weight")
                .ok_or_else(|| PolicyError::MissingTensor {
                    path: "<policy>".into(),
                    name: "heads.weight".into(),
                })?;
            let bt = p
                .tensor("heads.bias")
                .ok_or_else(|| PolicyError::MissingTensor {
                    path: "<policy>".into(),
                    name: "heads.bias".into(),
                })?;
            let h = wt.dim(0)?;
            let mut heads = Vec::with_capacity(h);
            for k in 0..h {
                let wk = wt.get(k)?.flatten_all()?.to_vec1::<f32>()?;
                let bk = bt.get(k)?.to_vec1::<f32>()?;
                heads.push(DenseF32::new(&wk, &bk, a, w));
            }
            heads
        } else {
            vec![dense(p, "out")?]
        };
        let gen_pad = film
            .as_ref()
            .and_then(|f| f.hidden.iter().map(|d| d.out_pad()).max())
            .unwrap_or(0);
        let gb_pad = film.as_ref().map(|f| f.out.out_pad()).unwrap_or(0);
        let core = p.core();
        let fc1 = dense(p, "fc1")?;
        let fc2 = dense(p, "fc2")?;
        Ok(Self {
            arch,
            obs_dim: n,
            cond_dim: cfg.cond_dim(),
            action_dim: a,
            width: w,
            activation: cfg.activation,
            mean: core.normalizer().mean().to_vec(),
            std: core.normalizer().std().to_vec(),
            cont: core.continuous_encoder().clone(),
            onehot: core.one_hot_encoder().clone(),
            concat_cond,
            xin: vec![0.0; n + if concat_cond { c } else { 0 }],
            h1: vec![0.0; fc1.out_pad()],
            fc1,
            film,
            h2: vec![0.0; fc2.out_pad()],
            fc2,
            yout: vec![0.0; out[0].out_pad()],
            out,
            kernel: Kernel::detect(),
            enc: vec![0.0; c.max(1)],
            gen_a: vec![0.0; gen_pad],
            gen_b: vec![0.0; gen_pad],
            gb: vec![0.0; gb_pad],
        })
    }

    /// Loads a policy file ([`Policy::load`], candle is used here only) and prepares it.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_policy(&Policy::load(path)?)
    }

    /// The architecture.
    pub fn architecture(&self) -> Architecture {
        self.arch
    }

    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Raw conditioning length (`fixed` ignores its conditioning; any length is accepted).
    pub fn cond_dim(&self) -> usize {
        self.cond_dim
    }

    /// Action length.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The matrix kernel in use (the fastest one the CPU supports, unless set).
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Selects the matrix kernel (for testing and timing). Errors if the CPU lacks it.
    pub fn set_kernel(&mut self, kernel: Kernel) -> Result<()> {
        if !kernel.is_supported() {
            return Err(PolicyError::InvalidConfig(format!(
                "{kernel:?} kernel not supported by this CPU"
            )));
        }
        self.kernel = kernel;
        Ok(())
    }

    /// Mean action for one raw observation and raw conditioning row.
    ///
    /// Errors (without allocating) if `obs.len() != obs_dim`, `cond.len() != cond_dim` (not
    /// checked for `fixed`) or `action_out.len() != action_dim`.
    pub fn act(&mut self, obs: &[f32], cond: &[f32], action_out: &mut [f32]) -> Result<()> {
        let (n, w, a) = (self.obs_dim, self.width, self.action_dim);
        let check = |what, expected, got| {
            if expected != got {
                Err(PolicyError::Shape {
                    what,
                    expected,
                    got,
                })
            } else {
                Ok(())
            }
        };
        check("deploy obs", n, obs.len())?;
        check("deploy action", a, action_out.len())?;
        let uses_cond = self.arch.uses_conditioning();
        if uses_cond {
            check("deploy cond", self.cond_dim, cond.len())?;
        }
        for (((x, &o), &m), &s) in self.xin.iter_mut().zip(obs).zip(&self.mean).zip(&self.std) {
            *x = (o - m) / s;
        }
        let c = if !uses_cond {
            0
        } else if self.arch.is_discrete() {
            let c = self.onehot.out_dim();
            self.onehot.encode_row(cond, &mut self.enc[..c]);
            c
        } else {
            let c = self.cont.out_dim();
            self.cont.encode_row(cond, &mut self.enc[..c]);
            c
        };
        if self.concat_cond {
            self.xin[n..n + c].copy_from_slice(&self.enc[..c]);
        }
        let kernel = self.kernel;
        self.fc1.forward(&self.xin, &mut self.h1, kernel);
        self.activation.apply_slice(&mut self.h1[..w]);
        if let Some(f) = &self.film {
            if f.hidden.is_empty() {
                f.out.forward(&self.enc, &mut self.gb, kernel);
            } else {
                let (mut src, mut dst) = (&mut self.gen_a, &mut self.gen_b);
                for (i, l) in f.hidden.iter().enumerate() {
                    let m = l.n_out();
                    if i == 0 {
                        l.forward(&self.enc, dst, kernel);
                    } else {
                        l.forward(src, dst, kernel);
                    }
                    f.activation.apply_slice(&mut dst[..m]);
                    std::mem::swap(&mut src, &mut dst);
                }
                f.out.forward(src, &mut self.gb, kernel);
            }
            for i in 0..w {
                let gamma = self.gb[i] + 1.0;
                self.h1[i] = self.h1[i] * gamma + self.gb[w + i];
            }
        }
        self.fc2.forward(&self.h1, &mut self.h2, kernel);
        self.activation.apply_slice(&mut self.h2[..w]);
        let head = if self.arch == Architecture::MultiheadD {
            self.onehot.joint_bin(cond)
        } else {
            0
        };
        self.out[head].forward(&self.h2, &mut self.yout, kernel);
        action_out.copy_from_slice(&self.yout[..a]);
        Ok(())
    }

    /// Mean actions for a batch of `b` rows: row `r` of `actions_out` is
    /// [`DeployPolicy::act`] of row `r` of `obs` and `cond` (the same kernels, row by row, so
    /// the results are bitwise those of `b` calls to `act`); no allocation.
    ///
    /// # Shapes
    /// `obs: (b, obs_dim)`, `cond: (b, cond_dim)` (ignored by `fixed`: any length),
    /// `actions_out: (b, action_dim)`, all flat row-major; `b = obs.len() / obs_dim`, `b = 0`
    /// allowed.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] (before any row is computed) if `obs.len()` is not a multiple of
    /// `obs_dim`, or `cond` / `actions_out` do not have `b` rows.
    pub fn act_batch(&mut self, obs: &[f32], cond: &[f32], actions_out: &mut [f32]) -> Result<()> {
        let (n, c, a) = (self.obs_dim, self.cond_dim, self.action_dim);
        let b = obs.len() / n;
        let shape = |what, expected, got| PolicyError::Shape {
            what,
            expected,
            got,
        };
        if b * n != obs.len() {
            return Err(shape(
                "deploy batch obs (a multiple of obs_dim)",
                (b + 1) * n,
                obs.len(),
            ));
        }
        if actions_out.len() != b * a {
            return Err(shape(
                "deploy batch actions (b * action_dim)",
                b * a,
                actions_out.len(),
            ));
        }
        let uses_cond = self.arch.uses_conditioning();
        if uses_cond && cond.len() != b * c {
            return Err(shape("deploy batch cond (b * cond_dim)", b * c, cond.len()));
        }
        for (r, (o, out)) in obs
            .chunks_exact(n)
            .zip(actions_out.chunks_exact_mut(a))
            .enumerate()
        {
            let z = if uses_cond {
                &cond[r * c..(r + 1) * c]
            } else {
                &[][..]
            };
            self.act(o, z, out)?;
        }
        Ok(())
    }
}
