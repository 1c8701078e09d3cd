//! Conditioned policies for user-steerable control (being written).
pub mod policy;
pub use policy::{ConditionedPolicy, ValueFunction};
