//! The shipped policies, embedded in the library (and so in every binary) with
//! `include_bytes!`: an installed `fly` flies them from any folder, with no source tree.
//!
//! Each is a policy folder of `racing/assets/` (its `policy.safetensors` and `env.toml`);
//! [`crate::run::LoadedPolicy::shipped`] loads one by name, and the command line takes
//! `--policy shipped:NAME`. The folders stay in the repository as the files the tests and
//! the docs read.

/// One embedded policy folder.
#[derive(Clone, Copy, Debug)]
pub struct ShippedPolicy {
    /// Its name, the folder's under `racing/assets/` (`default`, `view`, ...).
    pub name: &'static str,
    /// What it is, in a line.
    pub about: &'static str,
    /// `policy.safetensors`.
    pub policy: &'static [u8],
    /// `env.toml`: the environment it was trained in.
    pub env_toml: &'static str,
}

macro_rules! shipped {
    ($name:literal, $about:literal) => {
        ShippedPolicy {
            name: $name,
            about: $about,
            policy: include_bytes!(concat!("../assets/", $name, "/policy.safetensors")),
            env_toml: include_str!(concat!("../assets/", $name, "/env.toml")),
        }
    };
}

/// Every shipped policy; the first is the default.
pub const SHIPPED: [ShippedPolicy; 5] = [
    shipped!(
        "default",
        "film*-c on Split-S, knob: max TWR in [1.6, 4.5] (the recipe, seed 3: RESULTS.md exp48)"
    ),
    shipped!(
        "robust",
        "film*-c on Split-S, max TWR, trained for model error, latency and noise"
    ),
    shipped!(
        "view",
        "film*-c on Split-S, knob: viewing-direction offset in [-45, 45] deg"
    ),
    shipped!(
        "twr-view",
        "film*-c on Split-S, two knobs: max TWR and viewing offset"
    ),
    shipped!(
        "exp3",
        "film*-c on Split-S, max TWR: the default of sessions 1-22 (RESULTS.md exp3)"
    ),
];

/// The prefix that names a shipped policy on the command line (`--policy shipped:view`).
pub const PREFIX: &str = "shipped:";

/// The shipped policy called `name`, if there is one.
pub fn find(name: &str) -> Option<&'static ShippedPolicy> {
    SHIPPED.iter().find(|s| s.name == name)
}

/// The default policy (`fly` without `--policy`).
pub fn default_policy() -> &'static ShippedPolicy {
    &SHIPPED[0]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_policy_is_its_assets_folder() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
        for s in &SHIPPED {
            let d = dir.join(s.name);
            assert_eq!(
                std::fs::read(d.join("policy.safetensors")).unwrap(),
                s.policy,
                "{}",
                s.name
            );
            assert_eq!(
                std::fs::read_to_string(d.join("env.toml")).unwrap(),
                s.env_toml
            );
        }
        assert_eq!(default_policy().name, "default");
        assert!(find("view").is_some() && find("nope").is_none());
    }
}
