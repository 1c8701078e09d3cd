//! The conditioned-policy and value-function traits that learners (`rl`) program against.
//!
//! Contract (other crates rely on it; extend, do not change):
//! - Inputs are batched candle tensors on the CPU: `obs` of shape `(b, obs_dim)` holding **raw**
//!   observations (the network applies its own frozen observation normalizer first), and `cond`
//!   of shape `(b, cond_dim)` holding the **raw** user conditioning in physical units (e.g. max
//!   TWR 3.2); the network applies its own encoder (continuous or one-hot) internally.
//! - The action distribution is a diagonal Gaussian with a state-independent learned log-std,
//!   shared by every conditioning (`log_std`) or, where a policy says so
//!   (`conditioned_log_std` returns rows), a function of the conditioning alone.
//! - Observation normalization is part of the network: `set_obs_normalizer(mean, std)` freezes
//!   `(obs - mean) / std` as the first operation (identity until set), and it is saved with it.
//! - `named_vars()` lists every trainable variable in a stable order with a stable name, so that
//!   a learner can build an optimizer, clip gradients and checkpoint moments by name.

use candle_core::{Result, Tensor, Var};

/// A policy mapping (observation, conditioning) to a diagonal Gaussian over actions.
pub trait ConditionedPolicy {
    /// Length of one observation row.
    fn obs_dim(&self) -> usize;
    /// Length of one raw conditioning row.
    fn cond_dim(&self) -> usize;
    /// Length of one action row.
    fn action_dim(&self) -> usize;
    /// Mean action.
    ///
    /// # Shapes
    /// `obs: (b, obs_dim)`, `cond: (b, cond_dim)` -> `(b, action_dim)`
    fn mean(&self, obs: &Tensor, cond: &Tensor) -> Result<Tensor>;
    /// The state-independent log standard deviation, shape `(action_dim,)` (for a
    /// conditioned log-std, its value at encoded conditioning 0).
    fn log_std(&self) -> Tensor;
    /// The log standard deviation of each row where it depends on the conditioning, or `None`
    /// (the default) where every row has [`ConditionedPolicy::log_std`].
    ///
    /// # Shapes
    /// `cond: (b, cond_dim)` -> `(b, action_dim)`
    fn conditioned_log_std(&self, _cond: &Tensor) -> Result<Option<Tensor>> {
        Ok(None)
    }
    /// Every trainable variable, in a stable order, with its tensor name in the saved file.
    fn named_vars(&self) -> Vec<(String, Var)>;
    /// Freeze the observation normalization `(obs - mean) / std` (each of length `obs_dim`).
    fn set_obs_normalizer(&mut self, mean: &[f32], std: &[f32]) -> Result<()>;

    /// A raw-buffer copy of the network (weights, `log_std`, normalizer, encoder) for learners
    /// that run their own forward, backward and optimizer step ([`crate::flat`]), or `None`
    /// (the default) where the network has no such form. The copy does not follow later
    /// changes of the variables; [`crate::flat::FlatNet::write_to_vars`] writes it back.
    fn flat_net(&self) -> Result<Option<crate::flat::FlatNet>> {
        Ok(None)
    }

    /// The action distribution `N(mean(obs, cond), diag(exp(log_std))^2)`, with
    /// `log_prob`, `entropy` and `sample` (see [`crate::DiagGaussian`]).
    ///
    /// # Shapes
    /// `obs: (b, obs_dim)`, `cond: (b, cond_dim)` -> mean `(b, action_dim)`, log-std `(action_dim,)`
    /// (or `(b, action_dim)` where [`ConditionedPolicy::conditioned_log_std`] gives rows)
    fn distribution(
        &self,
        obs: &Tensor,
        cond: &Tensor,
    ) -> Result<crate::distribution::DiagGaussian> {
        let log_std = match self.conditioned_log_std(cond)? {
            Some(rows) => rows,
            None => self.log_std(),
        };
        Ok(crate::distribution::DiagGaussian::new(
            self.mean(obs, cond)?,
            log_std,
        ))
    }
}

/// A state-value function over the same inputs as the policy.
pub trait ValueFunction {
    /// State value.
    ///
    /// # Shapes
    /// `obs: (b, obs_dim)`, `cond: (b, cond_dim)` -> `(b,)`
    fn value(&self, obs: &Tensor, cond: &Tensor) -> Result<Tensor>;
    /// Every trainable variable, in a stable order, with its tensor name in the saved file.
    fn named_vars(&self) -> Vec<(String, Var)>;
    /// Freeze the observation normalization `(obs - mean) / std` (each of length `obs_dim`).
    fn set_obs_normalizer(&mut self, mean: &[f32], std: &[f32]) -> Result<()>;
    /// A raw-buffer copy of the network for learners that run their own forward and backward
    /// ([`crate::flat`]); its output is the value `(b, 1)`. `None` (the default) where the
    /// network has no such form.
    fn flat_net(&self) -> Result<Option<crate::flat::FlatNet>> {
        Ok(None)
    }
}
