//! Size limits of a configuration, checked before anything is allocated, so that a file whose
//! metadata claims a width of 2e9 is an error, not an allocation abort.
//!
//! `ucnc-policies` checks its configs against the same limits (it re-exports these).

use alloc::format;

use crate::error::{Error, Result};

/// Largest hidden width a config may ask for (the paper uses 128 / 512).
pub const MAX_WIDTH: usize = 16_384;
/// Largest observation length a config may ask for.
pub const MAX_OBS_DIM: usize = 16_384;
/// Largest action length a config may ask for.
pub const MAX_ACTION_DIM: usize = 1_024;
/// Largest number of raw conditioning dimensions (knobs).
pub const MAX_COND_DIM: usize = 64;
/// Largest one-hot bin count of one conditioning dimension.
pub const MAX_BINS: usize = 4_096;
/// Most heads (joint bins, `prod K_i`) a `multihead-d` policy may have.
pub const MAX_HEADS: usize = 4_096;
/// Most hidden layers of a FiLM MLP generator.
pub const MAX_GENERATOR_LAYERS: usize = 64;
/// Largest total parameter count of one network (about 1 GB of `f32` with its gradient and
/// AdamW moments in training); the networks of this workspace have about 0.3 M.
pub const MAX_PARAMS: usize = 64_000_000;

/// Checks `value <= max` for the size field `field`; the error names the field and the limit.
pub fn check_size(field: &str, value: usize, max: usize) -> Result<()> {
    if value > max {
        return Err(Error::InvalidConfig(format!(
            "{field} = {value} is larger than the limit {max}"
        )));
    }
    Ok(())
}

/// Parameter count of a two-hidden-layer MLP `n -> w -> w -> out` (weights and biases:
/// `n w + w + w^2 + w + w out + out`), in `u128` so no size can overflow it.
pub fn mlp_params(n: usize, w: usize, out: usize) -> u128 {
    let (n, w, out) = (n as u128, w as u128, out as u128);
    n * w + w + w * w + w + w * out + out
}

/// [`check_size`] for a total parameter count against [`MAX_PARAMS`]; `what` names the
/// network in the error (`"network"`, `"value network"`).
pub fn check_params(what: &str, params: u128) -> Result<()> {
    if params > MAX_PARAMS as u128 {
        return Err(Error::InvalidConfig(format!(
            "the {what} would have about {params} parameters, more than the limit {MAX_PARAMS}"
        )));
    }
    Ok(())
}
