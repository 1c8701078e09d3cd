//! Loading trained policies for evaluation and flight: a policy file plus the environment
//! config it was trained with (`env.toml` beside it), so the observation is rebuilt exactly.

use std::path::{Path, PathBuf};

use policies::{ConditionedPolicy, DeployPolicy, Policy};
use quadsim::{EnvConfig, ObservationLayout};

use crate::eval::Actor;
use crate::RacingError;

/// A trained policy ready to fly.
pub struct LoadedPolicy {
    /// Display name (the run folder or file stem, or a user label).
    pub label: String,
    /// The file it came from.
    pub path: PathBuf,
    /// The network.
    pub policy: Policy,
    /// The environment it was trained in, without the training-only randomization
    /// ([`EnvConfig::without_randomization`]): what evaluation and flight use.
    pub env: EnvConfig,
}

impl LoadedPolicy {
    /// Loads `path`: a run folder (holding `policy.safetensors` and `env.toml`) or a policy
    /// file with `env.toml` in the same folder, or `shipped:NAME`, a policy embedded in the
    /// library ([`crate::shipped`], [`Self::shipped`]).
    pub fn load(path: &Path) -> Result<Self, RacingError> {
        if let Some(name) = path
            .to_str()
            .and_then(|p| p.strip_prefix(crate::shipped::PREFIX))
        {
            let s = crate::shipped::find(name).ok_or_else(|| {
                let known: Vec<&str> = crate::shipped::SHIPPED.iter().map(|s| s.name).collect();
                RacingError::Input(format!(
                    "no shipped policy `{name}`; the shipped ones are {}",
                    known.join(", ")
                ))
            })?;
            return Self::shipped(s);
        }
        let (file, dir) = if path.is_dir() {
            (path.join("policy.safetensors"), path.to_path_buf())
        } else {
            (
                path.to_path_buf(),
                path.parent().map(Path::to_path_buf).unwrap_or_default(),
            )
        };
        let policy = Policy::load(&file)?;
        let env_path = dir.join("env.toml");
        let env = EnvConfig::from_toml_file(&env_path).map_err(|e| {
            RacingError::io(
                &env_path,
                format!("the environment config of this policy: {e}"),
            )
        })?;
        let label = if path.is_dir() {
            path.file_name()
        } else {
            path.file_stem()
        }
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "policy".into());
        Self::checked(label, file, policy, env, &env_path)
    }

    /// Loads a shipped policy from the bytes embedded in the library: no file is read.
    pub fn shipped(s: &crate::shipped::ShippedPolicy) -> Result<Self, RacingError> {
        let file = PathBuf::from(format!("{}{}", crate::shipped::PREFIX, s.name));
        let policy = Policy::from_bytes(s.policy, &file)?;
        let env_path = file.join("env.toml");
        let env = EnvConfig::from_toml_str(s.env_toml).map_err(|e| {
            RacingError::io(
                &env_path,
                format!("the environment config of this policy: {e}"),
            )
        })?;
        Self::checked(s.name.to_string(), file, policy, env, &env_path)
    }

    /// Joins a policy and its environment after checking that they fit (observation length,
    /// conditioning layout).
    fn checked(
        label: String,
        file: PathBuf,
        policy: Policy,
        env: EnvConfig,
        env_path: &Path,
    ) -> Result<Self, RacingError> {
        let env = env.without_randomization();
        let expect = env.observation.dim();
        if policy.obs_dim() != expect {
            return Err(RacingError::Mismatch(format!(
                "{}: the policy takes {} observations but {} describes {}",
                file.display(),
                policy.obs_dim(),
                env_path.display(),
                expect
            )));
        }
        check_conditioning_layout(&policy, &env, &file, env_path)?;
        check_observation_layout(&policy, &env, &file, env_path)?;
        Ok(Self {
            label,
            path: file,
            policy,
            env,
        })
    }

    /// Loads `path` as [`Self::load`] does, or the shipped default
    /// ([`crate::shipped::default_policy`], embedded) when `None`.
    pub fn load_or_default(path: Option<&Path>) -> Result<Self, RacingError> {
        match path {
            Some(p) => Self::load(p),
            None => Self::shipped(crate::shipped::default_policy()),
        }
    }

    /// Checks a conditioning value against the range the policy was trained on (the ranges
    /// stored in the policy file). Outside the range by more than [`FAR_OUTSIDE`] times its
    /// width the result would be extrapolation with no meaning: an error naming the component.
    /// Merely outside: `Ok(Some(warning))`. Inside (or `fixed`, which ignores it): `Ok(None)`.
    pub fn check_conditioning(&self, cond: &[f32]) -> Result<Option<String>, RacingError> {
        let ranges = &self.policy.config().conditioning.ranges;
        if ranges.is_empty() {
            return Ok(None);
        }
        if cond.len() != ranges.len() {
            return Err(RacingError::Mismatch(format!(
                "{}: conditioning {cond:?} has {} components, the policy takes {}",
                self.path.display(),
                cond.len(),
                ranges.len()
            )));
        }
        let mut warnings = Vec::new();
        for (i, (&c, r)) in cond.iter().zip(ranges).enumerate() {
            let (lo, hi) = (r.lo, r.hi);
            let width = (hi - lo).max(f32::EPSILON * hi.abs().max(1.0));
            if !c.is_finite() || c < lo - FAR_OUTSIDE * width || c > hi + FAR_OUTSIDE * width {
                return Err(RacingError::Mismatch(format!(
                    "{}: conditioning component {i} = {c} is far outside the trained range \
                     [{lo}, {hi}] (at most {FAR_OUTSIDE} range widths outside is flown); the \
                     policy's response there means nothing",
                    self.path.display()
                )));
            }
            if c < lo || c > hi {
                warnings.push(format!(
                    "conditioning component {i} = {c} is outside the trained range [{lo}, {hi}]: \
                     extrapolating"
                ));
            }
        }
        Ok((!warnings.is_empty()).then(|| warnings.join("; ")))
    }

    /// Errors unless the policy file holds `expected` (the architecture stored in the file, not
    /// the folder name, decides what the policy is).
    pub fn expect_architecture(&self, expected: policies::Architecture) -> Result<(), RacingError> {
        let found = self.policy.config().architecture;
        if found == expected {
            Ok(())
        } else {
            Err(RacingError::Mismatch(format!(
                "{} holds a {found} policy, expected {expected}",
                self.path.display()
            )))
        }
    }

    /// Flies this policy on the airframe in `path` from now on ([`crate::airframe`]: the
    /// airframe replaces `params`, the policy's own figures are kept).
    pub fn describe_airframe_file(&mut self, path: &Path) -> Result<(), RacingError> {
        self.env = crate::airframe::describe(&self.env, crate::airframe::read_airframe(path)?);
        Ok(())
    }

    /// Whether the network reads the conditioning (all but `fixed`).
    pub fn sees_conditioning(&self) -> bool {
        self.policy.cond_dim() > 0
    }

    /// A deterministic actor: the deployment forward a robot runs (`ucnc-deploy` through
    /// [`policies::DeployPolicy`]), its checked call (a non-finite input is an error, the
    /// action clamped to `[-1, 1]`), on the portable kernel, whose bits are the same on every
    /// CPU and on the flight controller's Cortex-M (`deploy/tests/qemu.rs`). So what `eval`,
    /// `fly`, `robustness` and the live page fly is what a robot would run, and their figures
    /// do not depend on the machine's vector instructions. A knob outside the trained range
    /// extrapolates here, as [`Self::check_conditioning`] has already allowed or refused it.
    pub fn actor(&self) -> PolicyActor {
        // a policy that loaded has the config and finite tensors the deploy forward needs
        let mut d = DeployPolicy::from_policy(&self.policy)
            .expect("a loaded policy converts to the deployment forward");
        d.inner_mut()
            .set_out_of_range(deploy::OutOfRange::Extrapolate);
        d.set_kernel(deploy::Kernel::Portable)
            .expect("the portable kernel runs everywhere");
        PolicyActor { policy: d }
    }
}

/// How far outside its trained range (in range widths) [`LoadedPolicy::check_conditioning`]
/// still flies a conditioning value (with a warning).
pub const FAR_OUTSIDE: f32 = 0.5;

/// Errors unless the conditioning the environment of `env_path` produces (its kind's size and
/// training ranges) is the one the policy was trained with.
/// The JSON a policy file records as its observation layout
/// ([`policies::Policy::observation_layout`]).
pub fn layout_json(layout: &ObservationLayout) -> String {
    // a layout is plain data (names, numbers, frame names): serializing cannot fail
    serde_json::to_string(layout).expect("an observation layout serializes")
}

/// Errors when the policy file records an observation layout (blocks, order, sizes, frames)
/// other than the one `env` describes, naming the first difference; a file that records none
/// (trained before the layout was recorded) passes, as the length check above is all it has.
fn check_observation_layout(
    policy: &Policy,
    env: &EnvConfig,
    file: &Path,
    env_path: &Path,
) -> Result<(), RacingError> {
    let Some(recorded) = policy.observation_layout() else {
        return Ok(());
    };
    let trained: ObservationLayout = serde_json::from_str(recorded).map_err(|e| {
        RacingError::Input(format!(
            "{}: its recorded observation layout does not parse: {e}",
            file.display()
        ))
    })?;
    let here = env.observation.layout();
    match trained.difference(&here) {
        None => Ok(()),
        Some(d) => Err(RacingError::Mismatch(format!(
            "{}: the policy was trained on another observation layout than {} describes \
             (`here` is the policy's, `the other layout` the environment's): {d}",
            file.display(),
            env_path.display(),
        ))),
    }
}

fn check_conditioning_layout(
    policy: &Policy,
    env: &EnvConfig,
    file: &Path,
    env_path: &Path,
) -> Result<(), RacingError> {
    let cfg = policy.config();
    if !cfg.architecture.uses_conditioning() {
        return Ok(());
    }
    let kind = env.conditioning.kind;
    if kind.dim() != cfg.cond_dim() {
        return Err(RacingError::Mismatch(format!(
            "{}: the policy takes {} conditioning values but {} describes {:?} conditioning \
             ({} values); this env.toml does not belong to this policy",
            file.display(),
            cfg.cond_dim(),
            env_path.display(),
            kind,
            kind.dim()
        )));
    }
    Ok(())
}

/// The deterministic actor of [`LoadedPolicy::actor`].
#[derive(Debug, Clone)]
pub struct PolicyActor {
    policy: DeployPolicy,
}

impl Actor for PolicyActor {
    fn act(&mut self, obs: &[f32], cond: &[f32], action: &mut [f32]) -> Result<(), RacingError> {
        let d = self.policy.cond_dim();
        let cond = &cond[..d.min(cond.len())];
        // An error is the flight's error: flying a zero action instead made a broken policy
        // look like an ordinary crash. (`fly` fills in the flight time.)
        self.policy
            .act_checked(obs, cond, action)
            .map_err(|e| RacingError::Inference {
                t: f64::NAN,
                message: e.to_string(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A copy of a shipped policy folder with `edit` applied to its `env.toml`.
    fn edited_copy(name: &str, tag: &str, edit: impl Fn(&str) -> String) -> PathBuf {
        let src = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("assets")
            .join(name);
        let dir =
            std::env::temp_dir().join(format!("ucnc-layout-{name}-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(
            src.join("policy.safetensors"),
            dir.join("policy.safetensors"),
        )
        .unwrap();
        let env = std::fs::read_to_string(src.join("env.toml")).unwrap();
        std::fs::write(dir.join("env.toml"), edit(&env)).unwrap();
        dir
    }

    #[test]
    fn a_policy_refuses_an_environment_with_another_observation_layout() {
        // the shipped default records its layout; as shipped it loads
        let ok = edited_copy("default", "as-shipped", |s| s.to_string());
        let lp = LoadedPolicy::load(&ok).unwrap();
        assert!(lp.policy.observation_layout().is_some());
        // the gate corners in the body frame instead of the world frame: same length, other
        // meaning, and refused naming the block and both frames
        let body = edited_copy("default", "body-frame", |s| {
            s.replace(
                "[observation]\ngate = \"corners\"\nframe = \"world\"",
                "[observation]\ngate = \"corners\"\nframe = \"body\"",
            )
        });
        assert_ne!(
            std::fs::read_to_string(body.join("env.toml")).unwrap(),
            std::fs::read_to_string(ok.join("env.toml")).unwrap()
        );
        let Err(e) = LoadedPolicy::load(&body) else {
            panic!("a policy flew an environment with another observation layout");
        };
        assert!(matches!(e, RacingError::Mismatch(_)), "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("next_gate") && msg.contains("world") && msg.contains("body"),
            "{msg}"
        );
        // a policy file without a recorded layout (trained before it was recorded) still loads
        let mut p = Policy::load(ok.join("policy.safetensors")).unwrap();
        p.set_observation_layout(None);
        p.save(body.join("policy.safetensors")).unwrap();
        assert!(LoadedPolicy::load(&body).is_ok());
        for d in [ok, body] {
            std::fs::remove_dir_all(d).unwrap();
        }
    }

    #[test]
    fn every_shipped_policy_records_the_layout_its_environment_describes() {
        for s in &crate::shipped::SHIPPED {
            let lp = LoadedPolicy::shipped(s).unwrap();
            let recorded = lp.policy.observation_layout().unwrap_or_else(|| {
                panic!("shipped policy {} records no observation layout", s.name)
            });
            assert_eq!(
                recorded,
                layout_json(&lp.env.observation.layout()),
                "{}",
                s.name
            );
        }
    }
}
