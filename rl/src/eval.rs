//! Policy evaluation on a vector environment.

use candle_core::{Device, Tensor};
use policies::ConditionedPolicy;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::env::VecEnv;
use crate::error::{Result, RlError};

/// Result of [`evaluate`].
#[derive(Clone, Debug, PartialEq)]
pub struct EvalStats {
    /// Undiscounted return of each evaluated episode.
    pub returns: Vec<f64>,
    /// Length of each evaluated episode.
    pub lengths: Vec<u32>,
    /// Mean of `returns`.
    pub mean_return: f64,
    /// Population standard deviation of `returns`.
    pub std_return: f64,
    /// Mean of `lengths`.
    pub mean_length: f64,
}

/// Run `episodes` complete episodes with `policy` (mean action if `deterministic`, otherwise a
/// Gaussian sample from a ChaCha8 stream seeded by `seed`) after `env.reset(seed)`.
///
/// Episodes are spread evenly over the envs (env `i` contributes its first
/// `episodes / num_envs` episodes, plus one for `i < episodes % num_envs`), so short episodes
/// are not over-represented (as SB3's `evaluate_policy`). The policy's frozen observation
/// normalizer is used as is.
pub fn evaluate<P: ConditionedPolicy, E: VecEnv>(
    policy: &P,
    env: &mut E,
    episodes: usize,
    deterministic: bool,
    seed: u64,
) -> Result<EvalStats> {
    let spec = env.spec();
    if policy.obs_dim() != spec.obs_dim
        || policy.action_dim() != spec.action_dim
        || policy.cond_dim() != spec.cond_dim
    {
        return Err(RlError::ShapeMismatch("policy and env sizes differ".into()));
    }
    let n = spec.num_envs;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    env.reset(seed);
    let targets: Vec<usize> = (0..n)
        .map(|i| episodes / n + usize::from(i < episodes % n))
        .collect();
    let mut done_count = vec![0usize; n];
    let mut ret = vec![0.0f64; n];
    let mut len = vec![0u32; n];
    let (mut returns, mut lengths) = (Vec::new(), Vec::new());
    let std: Vec<f32> = policy
        .log_std()
        .to_vec1::<f32>()?
        .iter()
        .map(|l| l.exp())
        .collect();
    while returns.len() < episodes {
        let obs = Tensor::from_slice(env.observations(), (n, spec.obs_dim), &Device::Cpu)?;
        let cond = Tensor::from_slice(env.conditioning(), (n, spec.cond_dim), &Device::Cpu)?;
        let mut act = policy.mean(&obs, &cond)?.flatten_all()?.to_vec1::<f32>()?;
        if !deterministic {
            let row_std = match policy.conditioned_log_std(&cond)? {
                Some(ls) => Some(ls.exp()?.flatten_all()?.to_vec1::<f32>()?),
                None => None,
            };
            for (k, a) in act.iter_mut().enumerate() {
                let z: f32 = StandardNormal.sample(&mut rng);
                let sd = row_std.as_ref().map_or(std[k % spec.action_dim], |s| s[k]);
                *a += sd * z;
            }
        }
        env.step(&act)?;
        let (r, te, tr) = (env.rewards(), env.terminated(), env.truncated());
        for i in 0..n {
            ret[i] += r[i] as f64;
            len[i] += 1;
            if te[i] || tr[i] {
                if done_count[i] < targets[i] {
                    returns.push(ret[i]);
                    lengths.push(len[i]);
                }
                done_count[i] += 1;
                ret[i] = 0.0;
                len[i] = 0;
            }
        }
    }
    let k = returns.len().max(1) as f64;
    let mean_return = returns.iter().sum::<f64>() / k;
    let std_return = (returns
        .iter()
        .map(|r| (r - mean_return).powi(2))
        .sum::<f64>()
        / k)
        .sqrt();
    let mean_length = lengths.iter().map(|&l| l as f64).sum::<f64>() / k;
    Ok(EvalStats {
        returns,
        lengths,
        mean_return,
        std_return,
        mean_length,
    })
}
