//! Conditioned policies for user-steerable control (Bauersfeld et al., "User-Conditioned
//! Neural Control Policies for Mobile Robotics", ICRA 2023).
//!
//! (Full docs: see the architecture types in [`arch`].)

pub mod arch;
pub mod config;
pub mod deploy;
pub mod distribution;
pub mod error;
pub mod io;
mod kernels;
pub mod layers;
pub mod policy;
pub mod value;

pub use arch::{
    FilmC, FilmStarC, FilmStarD, Fixed, MultiheadD, NaiveC, NaiveD, Policy, PolicyCore,
};
pub use config::{Architecture, ConditioningSpec, PolicyConfig, ValueConfig};
pub use deploy::DeployPolicy;
pub use distribution::DiagGaussian;
pub use error::{PolicyError, Result};
pub use film::{Activation, CondRange, GeneratorConfig};
pub use io::{load_tensors, save_tensors, TensorFile};
pub use kernels::Kernel;
pub use layers::ObsNormalizer;
pub use policy::{ConditionedPolicy, ValueFunction};
pub use value::ValueNet;
