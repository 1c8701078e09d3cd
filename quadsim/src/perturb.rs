//! The simulator being wrong on purpose: model error, domain randomization, command latency
//! and observation noise. All off by default.
//!
//! A real quadrotor differs from the model its controller and policy were built on. Here the
//! **model** is [`crate::EnvConfig::params`]: the action mapping (`c_max`), the thrust clamp
//! and the body-rate controller (inertia, mass, allocation with `c_l` and `kappa`) use it. The
//! **plant**, the rigid body that is integrated, uses the model's parameters times factors:
//!
//! ```text
//! plant.mass                = model.mass * s_m
//! plant.inertia[k]          = model.inertia[k] * s_J,k
//! plant.thrust_coeff        = model.thrust_coeff * s_cl        (f_i = c_l Omega_i^2)
//! plant.kappa               = model.kappa * s_kappa            (yaw torque per newton)
//! plant.motor_time_constant = model.motor_time_constant * s_mot
//! plant.residual.<row>[j]   = model.residual.<row>[j] * s_res,<row>,j
//! controller.rate_gains[k]  = model.rate_gains[k] * s_K,k      (the flight controller's gains)
//! ```
//!
//! The factors are the product of a fixed [`ModelError`] (`EnvConfig::model_error`: "the
//! real robot is 10 % heavier") and, when [`Randomization`] is enabled, of factors drawn
//! uniformly per episode from its ranges (domain randomization for training). A heavier plant
//! with a nominal controller gets less acceleration than commanded, as a real one would; the
//! policy sees it only through its observations. Because the motor speed limits and the
//! per-motor thrust clamp stay the model's, `s_cl` also scales the largest thrust available.
//!
//! **Latency**: the command `(c, omega_ref)` chosen at policy step `k` reaches the controller
//! `L` physics steps later (`L = EnvConfig::action_latency_steps` plus a per-episode draw
//! from [`Randomization::action_latency_steps`]); until then the previous command holds, and
//! an episode starts with the hover command `(g, 0)` in the pipeline. The low-level rate loop
//! itself runs without delay on the true body rates.
//!
//! **Observation noise** ([`ObservationNoise`]): zero-mean Gaussian white noise, drawn anew
//! every policy step, on the position (world, m), the velocity (body frame, m/s), the attitude
//! (a rotation by a random body-frame axis-angle vector `delta`, `R_obs = R exp([delta]x)`,
//! rad) and the body rates (rad/s). Every block of the observation (gate vectors included) is
//! computed from the perturbed estimate; reward, crashes and gates use the true state. Noise
//! and randomization draw from their own random stream, so switching them on does not change
//! the episodes' other random draws.
//!
//! Not modelled (so not covered by any margin measured with these tools): rotor drag and
//! blade flapping beyond what the residual polynomial fits, ground effect, battery voltage
//! sag (thrust falling over a flight), motor saturation dynamics beyond the speed clamp,
//! rotor inertia (gyroscopic torques of the spinning rotors), wind and turbulence, and
//! sensor models (IMU bias, camera exposure, estimator dynamics) beyond white noise.

use crate::error::{check_finite, check_non_negative, check_probability, invalid, prefix, Result};
use crate::params::QuadParams;
use crate::residual::ResidualCoeffs;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Multiplicative factors of the six residual rows (`fx`, `fy`, `fz`, `tx`, `ty`, `tz`); 1
/// leaves a row as the model has it, 0 switches it off.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ResidualScale {
    /// Factor of every `fx` coefficient (body-x force, "body-x drag"). Default 1.
    pub fx: f64,
    /// Factor of every `fy` coefficient. Default 1.
    pub fy: f64,
    /// Factor of every `fz` coefficient. Default 1.
    pub fz: f64,
    /// Factor of every `tx` coefficient. Default 1.
    pub tx: f64,
    /// Factor of every `ty` coefficient. Default 1.
    pub ty: f64,
    /// Factor of every `tz` coefficient. Default 1.
    pub tz: f64,
}

impl Default for ResidualScale {
    fn default() -> Self {
        Self::uniform(1.0)
    }
}

impl ResidualScale {
    /// The same factor for every row.
    pub fn uniform(s: f64) -> Self {
        Self {
            fx: s,
            fy: s,
            fz: s,
            tx: s,
            ty: s,
            tz: s,
        }
    }

    /// The row factors as one factor per residual coefficient.
    pub fn coeffs(&self) -> ResidualCoeffs {
        ResidualCoeffs {
            fx: [self.fx; 5],
            fy: [self.fy; 5],
            fz: [self.fz; 10],
            tx: [self.tx; 3],
            ty: [self.ty; 3],
            tz: [self.tz; 3],
        }
    }

    fn rows(&self) -> [(&'static str, f64); 6] {
        [
            ("fx", self.fx),
            ("fy", self.fy),
            ("fz", self.fz),
            ("tx", self.tx),
            ("ty", self.ty),
            ("tz", self.tz),
        ]
    }
}

/// How the residual rows are scaled in a set of [`Factors`]: per row ([`ResidualScale`], what
/// a user writes in `model_error`) or per coefficient ([`ResidualCoeffs`], a randomization
/// draw). Implemented by those two only.
pub trait ResidualFactors: Clone + std::fmt::Debug + PartialEq {
    /// The factors that leave every residual coefficient as the model has it (all 1).
    fn identity() -> Self;
}

impl ResidualFactors for ResidualScale {
    fn identity() -> Self {
        Self::uniform(1.0)
    }
}

impl ResidualFactors for ResidualCoeffs {
    fn identity() -> Self {
        Self::filled(1.0)
    }
}

/// Factors of the plant over the model (see the module docs for how each applies), 1 = as
/// modelled; the residual scaled as `R` says. One struct for the two uses:
/// [`ModelError`] (residual per row, the `model_error` section users write) and
/// [`PlantFactors`] (residual per coefficient, what an episode flies).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Factors<R: ResidualFactors> {
    /// Mass factor `s_m`. Default 1.
    pub mass: f64,
    /// Inertia factors per body axis `s_J`. Default (1, 1, 1).
    pub inertia: [f64; 3],
    /// Thrust coefficient factor `s_cl`. Default 1.
    pub thrust_coeff: f64,
    /// Yaw torque coefficient factor `s_kappa`. Default 1.
    pub torque_coeff: f64,
    /// Motor time constant factor `s_mot`. Default 1.
    pub motor_time_constant: f64,
    /// Rate-controller gain factors per axis `s_K` (the controller's, not the plant's).
    /// Default (1, 1, 1).
    pub rate_gains: [f64; 3],
    /// Residual factors: per row ([`ModelError`]) or per coefficient ([`PlantFactors`]).
    /// Default all 1.
    pub residual: R,
}

impl<R: ResidualFactors> Default for Factors<R> {
    fn default() -> Self {
        Self {
            mass: 1.0,
            inertia: [1.0; 3],
            thrust_coeff: 1.0,
            torque_coeff: 1.0,
            motor_time_constant: 1.0,
            rate_gains: [1.0; 3],
            residual: R::identity(),
        }
    }
}

impl<R: ResidualFactors> Factors<R> {
    /// Whether every factor is 1.
    pub fn is_identity(&self) -> bool {
        *self == Self::default()
    }

    /// The same factors with the residual scaled by `residual` instead.
    pub fn with_residual<S: ResidualFactors>(&self, residual: S) -> Factors<S> {
        Factors {
            mass: self.mass,
            inertia: self.inertia,
            thrust_coeff: self.thrust_coeff,
            torque_coeff: self.torque_coeff,
            motor_time_constant: self.motor_time_constant,
            rate_gains: self.rate_gains,
            residual,
        }
    }
}

/// A fixed difference between the plant and the model (see the module docs): [`Factors`]
/// with one factor per residual row, 1 = as modelled.
///
/// ```toml
/// [model_error]
/// mass = 1.1                          # the real robot is 10 % heavier
/// residual = { fx = 2.0 }             # and has twice the body-x drag
/// ```
pub type ModelError = Factors<ResidualScale>;

impl ModelError {
    /// Checks the factors (field names relative to `model_error.`).
    pub fn validate(&self) -> Result<()> {
        check_factor("mass", self.mass, false)?;
        for (k, s) in self.inertia.iter().enumerate() {
            check_factor(&format!("inertia[{k}]"), *s, false)?;
        }
        check_factor("thrust_coeff", self.thrust_coeff, false)?;
        check_factor("torque_coeff", self.torque_coeff, true)?;
        check_factor("motor_time_constant", self.motor_time_constant, false)?;
        for (k, s) in self.rate_gains.iter().enumerate() {
            check_factor(&format!("rate_gains[{k}]"), *s, false)?;
        }
        for (n, s) in self.residual.rows() {
            check_factor(&format!("residual.{n}"), s, true)?;
        }
        Ok(())
    }
}

fn check_factor(field: &str, s: f64, zero_ok: bool) -> Result<()> {
    check_finite(field, s)?;
    if s < 0.0 || (!zero_ok && s == 0.0) {
        let want = if zero_ok { ">= 0" } else { "> 0" };
        return Err(invalid(field, format!("a factor must be {want}, got {s}")));
    }
    Ok(())
}

/// Per-episode domain randomization: factor ranges `[lo, hi]`, each factor drawn uniformly
/// and independently (per axis for `inertia` and `rate_gains`, per coefficient for
/// `residual`), multiplying [`ModelError`]. `[1, 1]` (the default) leaves a parameter alone.
///
/// ```toml
/// [randomization]
/// mass = [0.85, 1.15]
/// residual = [0.0, 2.5]              # each residual coefficient between off and 2.5x
/// action_latency_steps = [0, 25]     # extra command delay, physics steps, inclusive
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Randomization {
    /// Probability that an episode is randomized; the others fly the plant of
    /// [`ModelError`] with the fixed latency. Default 1.
    pub probability: f64,
    /// Mass factor range. Default `[1, 1]`.
    pub mass: [f64; 2],
    /// Inertia factor range, drawn per axis. Default `[1, 1]`.
    pub inertia: [f64; 2],
    /// Thrust coefficient factor range. Default `[1, 1]`.
    pub thrust_coeff: [f64; 2],
    /// Yaw torque coefficient factor range. Default `[1, 1]`.
    pub torque_coeff: [f64; 2],
    /// Motor time constant factor range. Default `[1, 1]`.
    pub motor_time_constant: [f64; 2],
    /// Rate-controller gain factor range, drawn per axis. Default `[1, 1]`.
    pub rate_gains: [f64; 2],
    /// Residual coefficient factor range, drawn per coefficient. Default `[1, 1]`.
    pub residual: [f64; 2],
    /// One more factor for every residual coefficient at once, drawn once per episode (so
    /// that "much less / much more drag on every axis", down to none, is drawn as often as
    /// any other value). Default `[1, 1]`.
    pub residual_all: [f64; 2],
    /// Extra command latency (physics steps), integer range, inclusive. Default `[0, 0]`.
    pub action_latency_steps: [usize; 2],
    /// Extra observation noise while randomizing (training), independent of and added to
    /// `EnvConfig::observation_noise` (standard deviations combine as `sqrt(a^2 + b^2)`).
    /// Default none.
    pub observation_noise: ObservationNoise,
    /// Whether the drawn airframe is *described*: known to the flight stack, as a robot team's
    /// own airframe written into `[params]` is. Default false: the draw is an unmodelled
    /// error of the plant, as [`ModelError`] is.
    ///
    /// Described, each episode flies the airframe `D` that the drawn factors make of the
    /// model (rate gains included), as if `[params]` held `D`: the rate controller, the
    /// thrust ceiling `c_max` and the airframe figures of the observation
    /// (`observation.airframe`, [`crate::figures`]) are `D`'s, and the fixed [`ModelError`]
    /// acts on top of `D` as it acts on `[params]`. What stays the policy's own is what a
    /// described airframe keeps too: the thrust action scale (`thrust_action_max`). The drawn
    /// latency is known too (the observation's `latency` block shows it where switched on);
    /// observation noise is drawn as usual. For a policy that takes
    /// the airframe as an input: trained over described airframes, it is told which one it
    /// flies. Refused with the thrust adaptation on, whose prediction is the fixed model's.
    pub described: bool,
}

impl Default for Randomization {
    fn default() -> Self {
        Self {
            probability: 1.0,
            mass: [1.0; 2],
            inertia: [1.0; 2],
            thrust_coeff: [1.0; 2],
            torque_coeff: [1.0; 2],
            motor_time_constant: [1.0; 2],
            rate_gains: [1.0; 2],
            residual: [1.0; 2],
            residual_all: [1.0; 2],
            action_latency_steps: [0; 2],
            observation_noise: ObservationNoise::default(),
            described: false,
        }
    }
}

impl Randomization {
    /// Whether anything is randomized.
    pub fn is_active(&self) -> bool {
        let off = Self {
            probability: self.probability,
            described: self.described,
            ..Self::default()
        };
        *self != off && self.probability > 0.0
    }

    fn factor_ranges(&self) -> [(&'static str, [f64; 2], bool); 8] {
        [
            ("mass", self.mass, false),
            ("inertia", self.inertia, false),
            ("thrust_coeff", self.thrust_coeff, false),
            ("torque_coeff", self.torque_coeff, true),
            ("motor_time_constant", self.motor_time_constant, false),
            ("rate_gains", self.rate_gains, false),
            ("residual", self.residual, true),
            ("residual_all", self.residual_all, true),
        ]
    }

    /// Checks the ranges (field names relative to `randomization.`).
    pub fn validate(&self) -> Result<()> {
        check_probability("probability", self.probability)?;
        for (n, [lo, hi], zero_ok) in self.factor_ranges() {
            check_factor(&format!("{n}[0]"), lo, zero_ok)?;
            check_factor(&format!("{n}[1]"), hi, zero_ok)?;
            if lo > hi {
                return Err(invalid(n, format!("range [{lo}, {hi}] has lo > hi")));
            }
        }
        let [lo, hi] = self.action_latency_steps;
        if lo > hi {
            return Err(invalid(
                "action_latency_steps",
                format!("range [{lo}, {hi}] has lo > hi"),
            ));
        }
        self.observation_noise
            .validate()
            .map_err(|e| prefix(e, "observation_noise."))
    }

    /// Three corners of the ranges as fixed factor sets: all low, all high, and heaviest
    /// with the weakest thrust (the hardest to lift). Every validity condition of
    /// [`QuadParams::validate`] is a positivity bound or this lift bound, so these decide
    /// whether every plant in the ranges is valid.
    fn corners(&self) -> [(&'static str, PlantFactors); 3] {
        let at = |k: usize, mass: f64, thrust: f64| PlantFactors {
            mass,
            inertia: [self.inertia[k]; 3],
            thrust_coeff: thrust,
            torque_coeff: self.torque_coeff[k],
            motor_time_constant: self.motor_time_constant[k],
            rate_gains: [self.rate_gains[k]; 3],
            residual: ResidualCoeffs::filled(self.residual[k] * self.residual_all[k]),
        };
        [
            ("lower", at(0, self.mass[0], self.thrust_coeff[0])),
            ("upper", at(1, self.mass[1], self.thrust_coeff[1])),
            (
                "heaviest-weakest",
                at(0, self.mass[1], self.thrust_coeff[0]),
            ),
        ]
    }
}

/// Standard deviations of the observation noise (see the module docs); 0 = exact.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationNoise {
    /// Position noise, per axis (m). Default 0.
    pub position: f64,
    /// Body-frame velocity noise, per axis (m/s). Default 0.
    pub velocity: f64,
    /// Attitude noise, per axis of a body-frame axis-angle vector (rad). Default 0.
    pub attitude: f64,
    /// Body-rate noise, per axis (rad/s). Default 0.
    pub body_rates: f64,
}

impl ObservationNoise {
    /// Independent noise of both: each deviation `sqrt(a^2 + b^2)`.
    pub fn combined(&self, other: &Self) -> Self {
        let c = |a: f64, b: f64| a.hypot(b);
        Self {
            position: c(self.position, other.position),
            velocity: c(self.velocity, other.velocity),
            attitude: c(self.attitude, other.attitude),
            body_rates: c(self.body_rates, other.body_rates),
        }
    }

    /// Whether any noise is on.
    pub fn is_active(&self) -> bool {
        *self != Self::default()
    }

    /// Checks the deviations (field names relative to `observation_noise.`).
    pub fn validate(&self) -> Result<()> {
        check_non_negative("position", self.position)?;
        check_non_negative("velocity", self.velocity)?;
        check_non_negative("attitude", self.attitude)?;
        check_non_negative("body_rates", self.body_rates)?;
        Ok(())
    }
}

/// One complete set of plant factors (the product of [`ModelError`] and a randomization
/// draw): [`Factors`] with one factor per residual coefficient.
pub type PlantFactors = Factors<ResidualCoeffs>;

impl PlantFactors {
    /// The factors of a fixed model error.
    pub fn from_model_error(e: &ModelError) -> Self {
        e.with_residual(e.residual.coeffs())
    }

    /// `model_error` times one draw from `rand`'s ranges.
    pub fn sample(e: &ModelError, rand: &Randomization, rng: &mut impl Rng) -> Self {
        let mut f = Self::from_model_error(e);
        let mut draw = |[lo, hi]: [f64; 2]| {
            if lo == hi {
                lo
            } else {
                rng.gen_range(lo..=hi)
            }
        };
        f.mass *= draw(rand.mass);
        for s in &mut f.inertia {
            *s *= draw(rand.inertia);
        }
        f.thrust_coeff *= draw(rand.thrust_coeff);
        f.torque_coeff *= draw(rand.torque_coeff);
        f.motor_time_constant *= draw(rand.motor_time_constant);
        for s in &mut f.rate_gains {
            *s *= draw(rand.rate_gains);
        }
        f.residual.for_each_mut(|s| *s *= draw(rand.residual));
        let all = draw(rand.residual_all);
        f.residual.for_each_mut(|s| *s *= all);
        f
    }

    /// `(plant, controller model)`: the plant parameters and the parameters the rate
    /// controller is built from (the model with its gains scaled).
    pub fn apply(&self, model: &QuadParams) -> (QuadParams, QuadParams) {
        let mut plant = model.clone();
        plant.mass *= self.mass;
        for k in 0..3 {
            plant.inertia[k] *= self.inertia[k];
        }
        plant.thrust_coeff *= self.thrust_coeff;
        plant.kappa *= self.torque_coeff;
        plant.motor_time_constant *= self.motor_time_constant;
        plant.residual = model.residual.scaled_by(&self.residual);
        let mut ctrl = model.clone();
        for k in 0..3 {
            ctrl.rate_gains[k] *= self.rate_gains[k];
        }
        (plant, ctrl)
    }
}

/// Checks `model_error` and `randomization` together against the model: every plant they
/// can produce must be a valid [`QuadParams`] (errors name the corner).
pub fn validate_plants(
    model: &QuadParams,
    model_error: &ModelError,
    randomization: &Randomization,
) -> Result<()> {
    model_error
        .validate()
        .map_err(|e| prefix(e, "model_error."))?;
    randomization
        .validate()
        .map_err(|e| prefix(e, "randomization."))?;
    let base = PlantFactors::from_model_error(model_error);
    for (name, corner) in randomization.corners() {
        let mut f = base.clone();
        f.mass *= corner.mass;
        f.thrust_coeff *= corner.thrust_coeff;
        f.torque_coeff *= corner.torque_coeff;
        f.motor_time_constant *= corner.motor_time_constant;
        for k in 0..3 {
            f.inertia[k] *= corner.inertia[k];
            f.rate_gains[k] *= corner.rate_gains[k];
        }
        f.residual = f.residual.scaled_by(&corner.residual);
        let (plant, ctrl) = f.apply(model);
        for (what, p) in [("plant", plant), ("controller", ctrl)] {
            p.validate().map_err(|e| {
                invalid(
                    "model_error/randomization",
                    format!("the {name} corner of the ranges gives an invalid {what}: {e}"),
                )
            })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn identity_factors_leave_the_model_alone() {
        let m = QuadParams::default();
        let (p, c) = PlantFactors::from_model_error(&ModelError::default()).apply(&m);
        assert_eq!(p, m);
        assert_eq!(c, m);
    }

    #[test]
    fn factors_apply_where_the_docs_say() {
        let m = QuadParams::default();
        let e = ModelError {
            mass: 1.1,
            inertia: [1.2, 1.0, 0.8],
            thrust_coeff: 0.9,
            torque_coeff: 0.5,
            motor_time_constant: 1.5,
            rate_gains: [2.0, 1.0, 1.0],
            residual: ResidualScale {
                fx: 2.0,
                fz: 0.0,
                ..ResidualScale::default()
            },
        };
        let (p, c) = PlantFactors::from_model_error(&e).apply(&m);
        assert_eq!(p.mass, m.mass * 1.1);
        assert_eq!(
            p.inertia,
            [m.inertia[0] * 1.2, m.inertia[1], m.inertia[2] * 0.8]
        );
        assert_eq!(p.thrust_coeff, m.thrust_coeff * 0.9);
        assert_eq!(p.kappa, m.kappa * 0.5);
        assert_eq!(p.motor_time_constant, m.motor_time_constant * 1.5);
        assert_eq!(p.residual.fx[1], -0.52);
        assert_eq!(p.residual.fy, m.residual.fy);
        assert_eq!(p.residual.fz, [0.0; 10]);
        // the plant keeps the model's gains, the controller the model's physics
        assert_eq!(p.rate_gains, m.rate_gains);
        assert_eq!(c.rate_gains, [40.0, 20.0, 41.0]);
        assert_eq!(c.mass, m.mass);
    }

    #[test]
    fn draws_stay_in_their_ranges_and_cover_them() {
        let r = Randomization {
            mass: [0.9, 1.1],
            residual: [0.0, 2.0],
            ..Randomization::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for _ in 0..2000 {
            let mut f = PlantFactors::sample(&ModelError::default(), &r, &mut rng);
            assert!((0.9..=1.1).contains(&f.mass));
            assert_eq!(f.thrust_coeff, 1.0);
            let mut all = Vec::new();
            f.residual.for_each_mut(|s| all.push(*s));
            assert!(all.iter().all(|s| (0.0..=2.0).contains(s)));
            // coefficients are drawn independently
            assert!(all.windows(2).any(|w| w[0] != w[1]));
            lo = lo.min(f.mass);
            hi = hi.max(f.mass);
        }
        assert!(lo < 0.91 && hi > 1.09, "{lo} {hi}");
    }

    /// A change of one range (a table of bad ranges).
    type Change = fn(&mut Randomization);

    #[test]
    fn bad_ranges_name_the_field() {
        let m = QuadParams::default();
        // the default randomization with one range changed -> what the error names
        let cases: [(Change, &str); 4] = [
            (|r| r.mass = [1.2, 1.1], "randomization.mass"),
            (
                |r| r.motor_time_constant = [0.0, 1.0],
                "randomization.motor_time_constant[0]",
            ),
            (
                |r| r.action_latency_steps = [5, 1],
                "randomization.action_latency_steps",
            ),
            (|r| r.mass = [1.0, 5.0], "upper corner"),
        ];
        for (change, want) in cases {
            let mut r = Randomization::default();
            change(&mut r);
            let e = validate_plants(&m, &ModelError::default(), &r)
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{want}: {e}");
        }
        let e = ModelError {
            residual: ResidualScale {
                tz: f64::NAN,
                ..ResidualScale::default()
            },
            ..ModelError::default()
        };
        let s = validate_plants(&m, &e, &Randomization::default())
            .unwrap_err()
            .to_string();
        assert!(s.contains("model_error.residual.tz"), "{s}");
    }
}
