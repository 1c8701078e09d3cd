#![doc = include_str!("../README.md")]
//! # quadsim: a fast quadrotor racing simulator
//!
//! A 17-state quadrotor (paper eq. 1 of Bauersfeld et al., "User-Conditioned Neural Control
//! Policies for Mobile Robotics", ICRA 2023) with first-order motors, gray-box residual
//! aerodynamics and a body-rate low-level controller, gated race tracks, the paper's racing
//! task with user conditioning, and a batched, deterministic vector environment. No ML
//! dependency: the learner plugs in through the `ucnc-vecenv` contract, which [`RaceVecEnv`]
//! implements (below).
//!
//! ## Frames, units, conventions
//! * World frame: z up, gravity `g = (0, 0, -9.81)` m/s^2. Body frame: x forward, y left,
//!   z up (thrust direction). SI units everywhere; angles in rad unless a name ends in `_deg`.
//! * Quaternions are Hamilton `(w, x, y, z)`, `q_world_body` maps body to world vectors
//!   (one helper module: [`math`]).
//! * Rotor order, positions and spin directions: [`params`] (default front-right, rear-left,
//!   rear-right, front-left; rotors 1 and 2 clockwise seen from above).
//!
//! ## What is simulated (module by module)
//! * [`dynamics`]: `p_dot = v`, `q_dot = 1/2 q ⊗ (0, omega)`,
//!   `v_dot = 1/m q ⊙ (f_prop + f_res) + g`,
//!   `omega_dot = J^-1 (tau_prop + tau_res - omega x J omega)`,
//!   `Omega_dot = (Omega_cmd - Omega) / k_mot`; `f_i = c_l Omega_i^2` along body z,
//!   `tau_prop = sum r_i x f_i + s_i kappa f_i e_z`. Classic RK4 at `physics_dt` (1 ms),
//!   quaternion renormalized and motor speeds clamped to `[150, 2800]` rad/s after each step.
//! * [`residual`]: body-frame polynomial residual force/torque in `v_B`, `vhor`, `mean(Omega^2)`
//!   with configurable coefficients (default linear drag + induced lift, docs/DESIGN.md section 3).
//! * [`control`]: `tau = J K (omega_ref - omega) + omega x J omega`, `K = diag(20, 20, 41)`;
//!   allocation `f = A^-1 [m c, tau]`, `f_i` clamped to `[0, 9]` N, `Omega_cmd = sqrt(f / c_l)`;
//!   run at every physics step. Thrust clamped to `[0, c_max]`, rates to `(10, 10, 4)` rad/s.
//! * [`track`]: gates (center, heading, 1.5 m opening, 0.275 m rim), Split-S / Square / Figure-8
//!   built in, TOML tracks; pass and collision by segment-plane crossing between consecutive
//!   physics positions (no tunnelling at any speed); world box and floor; a missed gate
//!   (the next gate's plane crossed beside its frame within `EnvConfig::miss_radius`, default
//!   5 m) ends the episode like a crash. The drone is a point unless `EnvConfig::body_radius`
//!   gives it a size (a sphere that must clear the frame and the floor, tested when its centre
//!   crosses a gate plane: [`track::GateGeom::for_body`]); default 0, as in the paper.
//! * [`task`] ([`RaceEnv`]): action mapping, paper eq. (3) reward ([`RewardConfig`]), flying
//!   lap timing, crash (`terminated`) vs time limit (`truncated`), resets from per-gate buffers
//!   of recorded passing states with bounded perturbation ([`ResetConfig`]).
//! * [`conditioning`]: `zeta` = `[twr]`, `[view_offset_deg]` or `[twr, view_offset_deg]`,
//!   sampled per episode (default TWR in `[1.6, 4.5]`, view in `[-45, 45]` deg) or fixed,
//!   settable at any step. The TWR limit acts through the `r_twr` penalty and/or a clamp of
//!   the commanded thrust ([`ThrustLimitMode`]; evaluation should use a clamping mode).
//! * [`vec_env`] ([`RaceVecEnv`], a [`VecEnv`]): N envs stepped with rayon, flat `f32`
//!   buffers, same-step autoreset keeping the final observation, episode records, splitting
//!   into parts stepped on their own threads, state save and restore; env `i` owns a ChaCha8
//!   RNG seeded from `(seed, stream i)`, so results are identical for any thread count.
//! * [`replay`]: open-loop replay of motor or CTBR commands from a [`ReplaySetup`] (parameters
//!   and [`InitialState`]); its command line is the `quadsim-replay` binary of `racing-cli`.
//! * [`perturb`]: the simulator wrong on purpose, all off by default: a fixed model error
//!   (the integrated plant's mass, inertia, thrust and torque coefficients, motor time
//!   constant and residual rows times factors, while the controller and action mapping keep
//!   the model's values), per-episode domain randomization of those factors and of the
//!   latency, a command latency in physics steps, and Gaussian observation noise. Its module
//!   docs list what is *not* modelled (blade flapping beyond the residual fit, ground effect,
//!   battery sag, rotor inertia, wind, sensor models beyond white noise).
//! * [`adaptation`]: what a flight stack does about part of that error, off by default: an
//!   online estimate of the plant's thrust acceleration per unit of the model's (mass and
//!   thrust-coefficient error, battery sag's slow part) that rescales every thrust command.
//!
//! ## Observation (default `obs_dim` = 46; conditioning is NOT included)
//!
//! | block | len | content |
//! |---|---|---|
//! | 0..3 | 3 | position, world (m) |
//! | 3..6 | 3 | velocity, body frame (m/s) |
//! | 6..15 | 9 | `R_world_body`, row-major |
//! | 15..18 | 3 | body rates (rad/s) (`body_rates = on`) |
//! | 18..30 | 12 | next gate's 4 inner corners minus position, world frame (`gate = corners`) |
//! | 30..42 | 12 | gate after next: its corners minus the next gate's corners (`next_next = on`) |
//! | 42..46 | 4 | previous action in `[-1, 1]` (`previous_action = on`) |
//! | after the previous action | 9 | airframe figures ([`figures`]: thrust ceiling, inertia over mass, motor lag, yaw torque, drag; `airframe = on`, default off) |
//! | then | 1 | the command latency the flight stack knows (s; `latency = on`, default off) |
//! | then | 10 k | `history = k` (default 0): per earlier step, newest first, the body velocity and body rates observed then and the action chosen then |
//!
//! Other options ([`ObservationConfig`]): `gate = center` (3 + 3 instead of 12 + 12),
//! `frame = body` (gate vectors rotated into the body frame), each optional block off.
//! Sizes: paper ([`ObservationConfig::paper`]) 18; `center` with all blocks on 28; `corners`
//! with all blocks off 27; default 46. [`ObservationLayout`] ([`observation`]) is the one
//! description of where each block sits for given options (name, offset, size, frame; serde
//! serializable, printable): the observation's length, the writer and any tool that reads
//! single blocks use it.
//!
//! ## Action (`action_dim` = 4)
//! `[thrust, roll rate, pitch rate, yaw rate]` in `[-1, 1]` (clipped; NaN read as 0):
//! `c = (a0 + 1) / 2 * c_max` (`c_max` = 36 N / 0.807 kg = 44.6 m/s^2), rates `a1..3 * (10, 10, 4)` rad/s.
//! Hover is `a0 = 2 g / c_max - 1 = -0.56`.
//!
//! ## Quick start
//! [`RaceVecEnv`] implements the workspace's vector-environment contract, [`VecEnv`] (crate
//! `ucnc-vecenv`, re-exported here; `rl::VecEnv` is the same trait), so a learner trains on it
//! with no adapter.
//! ```
//! use ucnc_quadsim::{EnvConfig, ObsBlock, RaceVecEnv, VecEnv};
//! let mut env = RaceVecEnv::new(EnvConfig::default(), 4).unwrap();
//! env.reset(42);
//! let spec = env.spec();
//! assert_eq!((spec.obs_dim, spec.action_dim), (46, 4));
//! assert_eq!(spec.cond_dim, 1); // [twr]
//! assert_eq!(env.observation_layout().range(ObsBlock::NEXT_GATE), Some(18..30));
//! let actions = vec![-0.56f32, 0.0, 0.0, 0.0].repeat(4);
//! env.step(&actions).unwrap();
//! assert_eq!(env.rewards().len(), 4);
//! for ep in env.episode_infos() {
//!     println!("env {} ended: return {}", ep.env, ep.episode_return);
//! }
//! assert!(env.step(&actions[..3]).is_err()); // a wrong action length is an error
//! // a `fixed` policy trained at one knob value sees no conditioning (the sim still applies it)
//! let hidden = RaceVecEnv::new(EnvConfig::default(), 4).unwrap().without_conditioning();
//! assert_eq!(hidden.spec().cond_dim, 0);
//! ```
//!
//! ## Configuration files
//! [`EnvConfig`], [`QuadParams`] and [`Track`] are serde structs with `Default`,
//! `deny_unknown_fields` and `validate()`; load with `from_toml_file`. Every bad value gives a
//! [`QuadsimError`] naming the field, never a panic.

#![warn(missing_docs)]

pub mod adaptation;
pub mod conditioning;
pub mod config;
pub mod control;
pub mod dynamics;
pub mod error;
pub mod figures;
pub mod math;
pub mod observation;
pub mod params;
pub mod perturb;
pub mod replay;
pub mod residual;
pub mod task;
pub mod track;
pub mod vec_env;

pub use adaptation::ThrustAdaptation;
pub use conditioning::{
    Conditioning, ConditioningConfig, ConditioningKind, ConditioningSampling, FocusedChange,
    KnobChanges,
};
pub use config::{
    EnvConfig, PerceptionAngle, ResetConfig, RewardConfig, ThrustLimitMode, TrackSource,
};
pub use control::RateController;
pub use dynamics::{QuadState, Quadrotor};
pub use error::QuadsimError;
pub use figures::{airframe_figures, AIRFRAME_FIGURES};
pub use observation::{
    BlockFrame, GateEncoding, ObsBlock, ObsFrame, ObservationConfig, ObservationLayout, Toggle,
};
pub use params::QuadParams;
pub use perturb::{
    Factors, ModelError, ObservationNoise, PlantFactors, Randomization, ResidualFactors,
    ResidualScale,
};
pub use replay::{InitialState, ReplaySetup};
pub use residual::ResidualCoeffs;
pub use task::{
    CrashKind, EnvShared, RaceEnv, RaceEnvSnapshot, RaceEnvSnapshotV1, RaceEnvSnapshotV2,
    StepResult,
};
pub use track::{BuiltinTrack, Crossing, Gate, GateGeom, StartPose, Track, WorldBox};
pub use vec_env::{
    RaceVecEnv, RaceVecEnvPart, RaceVecEnvSnapshot, RaceVecEnvSnapshotV1, RaceVecEnvSnapshotV2,
};
/// The vector-environment contract (crate `ucnc-vecenv`) that [`RaceVecEnv`] implements.
pub use vecenv::{EnvError, EnvSpec, EpisodeInfo, VecEnv, VecEnvPart};
