//! A training config's `[env]` tables fill in from the training defaults, not the
//! simulator's (regression: `[env.reset]` alone switched the thrust limit to the penalty).

use policies::ConditionedPolicy;
use quadsim::{BuiltinTrack, ThrustLimitMode, TrackSource};
use racing::train::{default_training_env, TrainConfig};

#[test]
fn partial_env_tables_keep_the_training_defaults() {
    let c = TrainConfig::parse_toml("[env.reset]\nstart_probability = 0.3\n").unwrap();
    assert_eq!(c.env.thrust_limit, ThrustLimitMode::Clamp);
    assert_eq!(c.env.reset.start_probability, 0.3);
    assert_eq!(
        c.env.reset.buffer_size,
        default_training_env().reset.buffer_size
    );
    let none = TrainConfig::parse_toml("seed = 3\n").unwrap();
    assert_eq!(none.env, default_training_env());
    let explicit =
        TrainConfig::parse_toml("[env]\nthrust_limit = \"penalty_and_clamp\"\n").unwrap();
    assert_eq!(explicit.env.thrust_limit, ThrustLimitMode::PenaltyAndClamp);
}

#[test]
fn enum_tables_replace_instead_of_merging() {
    let c = TrainConfig::parse_toml("[env]\ntrack = { builtin = \"square\" }\n").unwrap();
    assert_eq!(c.env.track, TrackSource::Builtin(BuiltinTrack::Square));
    let f = TrainConfig::parse_toml("[env.track]\nfile = \"my_track.toml\"\n").unwrap();
    assert_eq!(f.env.track, TrackSource::File("my_track.toml".into()));
    let fixed = TrainConfig::parse_toml(
        "[env.conditioning]\nsampling = { fixed = { twr = 3.0, view_offset_deg = 0.0 } }\n",
    )
    .unwrap();
    assert_eq!(
        fixed.env.conditioning.twr_range,
        default_training_env().conditioning.twr_range
    );
}

#[test]
fn typos_in_env_tables_are_still_named() {
    let e = TrainConfig::parse_toml("[env.reset]\nstart_probabilty = 0.3\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("start_probabilty"), "{e}");
}

#[test]
fn shipped_recipes_train_with_the_clamp_alone() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../racing/configs");
    for f in [
        "splits-filmstar-twr.toml",
        "square-filmstar-twr.toml",
        "figure8-filmstar-twr.toml",
        "filmstar-twr-own-robot.toml",
        "splits-filmstar-twr-robust.toml",
        "splits-filmstar-twr-robust-finetune.toml",
    ] {
        let c = TrainConfig::from_toml_file(&dir.join(f)).unwrap();
        assert_eq!(c.env.thrust_limit, ThrustLimitMode::Clamp, "{f}");
    }
}

#[test]
fn an_mlp_film_generator_reaches_the_policy_and_its_file() {
    let text = "film_generator = { kind = \"mlp\", hidden = 8, hidden_layers = 1, activation = { kind = \"tanh\" } }\n";
    let mut c = TrainConfig::parse_toml(text).unwrap();
    let mlp = policies::GeneratorConfig::Mlp {
        hidden: 8,
        hidden_layers: 1,
        activation: policies::Activation::Tanh,
    };
    assert_eq!(c.film_generator, mlp);
    assert_eq!(c.policy_config(46).unwrap().film_generator, mlp);
    // written into train.toml, and read back the same
    let back = TrainConfig::parse_toml(&c.to_toml().unwrap()).unwrap();
    assert_eq!(back.film_generator, mlp);
    // a linear generator is not written at all
    assert!(!TrainConfig::default()
        .to_toml()
        .unwrap()
        .contains("film_generator"));
    // only the FiLM architectures have a generator
    c.architecture = policies::Architecture::NaiveC;
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("film_generator"), "{e}");
    // ... and one recipe trains every architecture: `with_architecture` (`train --arch`, the
    // campaign's `arch` lists, fixed references) keeps the generator where there is FiLM only
    c.architecture = policies::Architecture::FilmStarC;
    for (arch, kept) in [
        ("naive-c", false),
        ("fixed", false),
        ("film-c", true),
        ("film*-d", true),
    ] {
        let d = c.clone().with_architecture(arch.parse().unwrap());
        d.validate().unwrap_or_else(|e| panic!("{arch}: {e}"));
        assert_eq!(d.film_generator == mlp, kept, "{arch}");
    }
    assert!(c.fixed_twr_reference(2.0).validate().is_ok());

    // a tiny run trains with it, and its policy file carries the generator's tensors
    let dir = tempfile::tempdir().unwrap();
    let mut tiny = TrainConfig::tiny(4, 2);
    tiny.film_generator = mlp;
    let r = racing::train::run_training(&tiny, dir.path(), &Default::default()).unwrap();
    assert!(r.policy_path.is_some());
    let lp = racing::run::LoadedPolicy::load(dir.path()).unwrap();
    assert_eq!(lp.policy.config().film_generator, mlp);
    let names: Vec<String> = lp.policy.named_vars().into_iter().map(|(n, _)| n).collect();
    assert!(
        names.iter().any(|n| n == "film.generator.hidden0.weight"),
        "{names:?}"
    );
}
