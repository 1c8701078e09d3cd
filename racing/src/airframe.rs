//! Flying a policy on another airframe: a robot team's own quadrotor, described in a TOML file
//! of [`QuadParams`] (`mass`, `inertia`, `thrust_coeff`, `motor_time_constant`, `[residual]`,
//! ...; fields left out keep the paper platform's values), as `eval --airframe`, `robustness
//! --airframe`, `fly --airframe` and `train --airframe` read it.
//!
//! Describing the airframe tells every component the truth: the simulator, the rate
//! controller's allocation, the thrust adaptation's prediction and the thrust clamp. What the
//! policy learned stays the policy's: the thrust one action asks for
//! ([`quadsim::EnvConfig::thrust_action_max`]) and the drag the thrust adaptation pulls the
//! robot back to ([`quadsim::adaptation::ThrustAdaptation::reference_residual`]) are taken from
//! the policy's own `env.toml` (recorded there by `train`, or computed from the airframe it was
//! trained on where an older run folder does not record them). Without that a correctly
//! described robot flew worse than the same robot left unmodelled (RESULTS.md "Your own
//! airframe").
//!
//! ```
//! let policy_env = quadsim::EnvConfig::default();
//! let mut heavy = quadsim::QuadParams::default();
//! heavy.mass = 1.0;
//! let env = racing::airframe::describe(&policy_env, heavy);
//! assert_eq!(env.params.mass, 1.0);
//! // the action's thrust scale is still the one the policy trained with (36 N / 0.807 kg)
//! assert_eq!(env.thrust_action_scale(), 36.0 / 0.807);
//! ```

use std::path::Path;

use quadsim::{EnvConfig, QuadParams};

use crate::RacingError;

/// Reads and checks an airframe file (a TOML table of [`QuadParams`] fields).
pub fn read_airframe(path: &Path) -> Result<QuadParams, RacingError> {
    QuadParams::from_toml_file(path)
        .map_err(|e| RacingError::Input(format!("airframe {}: {e}", path.display())))
}

/// `policy_env` (the environment a policy was trained in) flown on `airframe`: the airframe
/// replaces `params`, the policy's own references are kept
/// ([`EnvConfig::recorded_for_policy`], computed from `policy_env` before the swap) and the
/// model error is left as it was.
pub fn describe(policy_env: &EnvConfig, airframe: QuadParams) -> EnvConfig {
    EnvConfig {
        params: airframe,
        ..policy_env.recorded_for_policy()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unrecorded_policy_keeps_the_references_of_the_airframe_it_trained_on() {
        let mut trained = EnvConfig::default();
        trained.thrust_adaptation.enabled = true;
        assert!(trained.thrust_action_max.is_none());
        let other = QuadParams {
            mass: 0.6,
            residual: quadsim::ResidualCoeffs::zero(),
            ..QuadParams::default()
        };
        let env = describe(&trained, other.clone());
        assert_eq!(env.params, other);
        assert_eq!(env.thrust_action_max, Some(QuadParams::default().c_max()));
        assert_eq!(
            env.thrust_adaptation.reference_residual,
            Some(QuadParams::default().residual)
        );
        // a recorded value is kept as recorded
        let recorded = EnvConfig {
            thrust_action_max: Some(40.0),
            ..trained
        };
        assert_eq!(describe(&recorded, other).thrust_action_max, Some(40.0));
    }

    #[test]
    fn a_bad_airframe_file_is_an_error_naming_the_file_and_field() {
        let dir = std::env::temp_dir().join(format!("ucnc-airframe-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.toml");
        std::fs::write(&p, "mass = -0.5\n").unwrap();
        let e = read_airframe(&p).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("mass"), "{e}");
        std::fs::write(&p, "mas = 0.5\n").unwrap();
        assert!(read_airframe(&p).is_err());
        let e = read_airframe(&dir.join("missing.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.toml"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_shipped_airframe_files_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("airframes");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                read_airframe(&p).unwrap();
                n += 1;
            }
        }
        assert!(n >= 1);
    }
}
