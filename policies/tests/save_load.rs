//! Save -> load gives bit-identical outputs; bad files give clear errors.

mod common;

use candle_core::Result;
use common::{cond_rows, pseudo, small_cfg};
use ucnc_policies::{
    Architecture, ConditionedPolicy, Policy, PolicyError, ValueConfig, ValueFunction, ValueNet,
};

fn perturb(p: &Policy) -> Result<()> {
    // Make FiLM generators nonzero so their tensors matter for the outputs.
    for (i, (_, v)) in p.named_vars().into_iter().enumerate() {
        let noise =
            common::pseudo(1, v.elem_count(), -0.3, 0.3, i as u64 + 77).reshape(v.shape())?;
        v.set(&(v.as_tensor() + noise)?)?;
    }
    Ok(())
}

#[test]
fn save_load_bit_identical_all_architectures() -> Result<()> {
    let dir = tempfile::tempdir()?;
    for arch in Architecture::ALL {
        let cfg = small_cfg(arch, 16);
        let mut p = Policy::new(&cfg, 5)?;
        perturb(&p)?;
        p.set_obs_normalizer(
            &[0.1, -0.2, 0.3, 0.0, 1.0, 2.0, -3.0],
            &[1.0, 2.0, 0.5, 0.25, 3.0, 1.5, 0.7],
        )?;
        let path = dir
            .path()
            .join(format!("{}.safetensors", arch.name().replace('*', "star")));
        p.save(&path)?;
        let q = Policy::load(&path)?;
        assert_eq!(q.config(), p.config());
        let obs = pseudo(33, 7, -4.0, 4.0, 1);
        let cond = cond_rows(33, 2);
        let a = p.mean(&obs, &cond)?.to_vec2::<f32>()?;
        let b = q.mean(&obs, &cond)?.to_vec2::<f32>()?;
        assert_eq!(a, b, "{arch}");
        assert_eq!(p.log_std().to_vec1::<f32>()?, q.log_std().to_vec1::<f32>()?);
        let names = |p: &Policy| {
            p.named_vars()
                .into_iter()
                .map(|(n, _)| n)
                .collect::<Vec<_>>()
        };
        assert_eq!(names(&p), names(&q));
        assert!(Policy::load_expecting(&path, &cfg).is_ok());
    }
    Ok(())
}

#[test]
fn the_observation_layout_travels_with_the_policy_file() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let mut p = Policy::new(&small_cfg(Architecture::FilmStarC, 8), 1)?;
    assert_eq!(p.observation_layout(), None);
    let path = dir.path().join("plain.safetensors");
    p.save(&path)?;
    assert_eq!(Policy::load(&path)?.observation_layout(), None);
    let layout = r#"{"blocks":[{"name":"position","offset":0,"size":7,"frame":"world"}]}"#;
    p.set_observation_layout(Some(layout.into()));
    let path = dir.path().join("with-layout.safetensors");
    p.save(&path)?;
    let q = Policy::load(&path)?;
    assert_eq!(q.observation_layout(), Some(layout));
    let bytes = std::fs::read(&path)?;
    assert_eq!(
        Policy::from_bytes(&bytes, "embedded")?.observation_layout(),
        Some(layout)
    );
    // the weights are the same with or without it
    let obs = pseudo(5, 7, -1.0, 1.0, 3);
    let cond = cond_rows(5, 2);
    assert_eq!(
        p.mean(&obs, &cond)?.to_vec2::<f32>()?,
        q.mean(&obs, &cond)?.to_vec2::<f32>()?
    );
    Ok(())
}

#[test]
fn value_save_load_bit_identical() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let mut cfg = ValueConfig::for_policy(&small_cfg(Architecture::FilmStarC, 8));
    cfg.hidden = 32;
    let mut v = ValueNet::new(&cfg, 3)?;
    v.set_obs_normalizer(&[1.0; 7], &[2.0; 7])?;
    let path = dir.path().join("v.safetensors");
    v.save(&path)?;
    let w = ValueNet::load(&path)?;
    let obs = pseudo(9, 7, -4.0, 4.0, 1);
    let cond = cond_rows(9, 2);
    assert_eq!(
        v.value(&obs, &cond)?.to_vec1::<f32>()?,
        w.value(&obs, &cond)?.to_vec1::<f32>()?
    );
    // A value file is not a policy.
    assert!(matches!(
        Policy::load(&path),
        Err(PolicyError::WrongKind { .. })
    ));
    Ok(())
}

#[test]
fn bad_files_give_errors() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let cfg = small_cfg(Architecture::FilmStarC, 8);
    let p = Policy::new(&cfg, 1)?;
    let good = dir.path().join("good.safetensors");
    p.save(&good)?;
    let bytes = std::fs::read(&good)?;

    // Missing file.
    let e = Policy::load(dir.path().join("nope.safetensors"));
    assert!(matches!(e, Err(PolicyError::Io { .. })), "{e:?}");

    // Truncated file (header intact, data cut) and garbage.
    for (name, data) in [
        ("trunc.safetensors", bytes[..bytes.len() - 10].to_vec()),
        ("short.safetensors", bytes[..5].to_vec()),
        (
            "garbage.safetensors",
            b"hello world, not a tensor file".to_vec(),
        ),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, data)?;
        let e = Policy::load(&path);
        assert!(
            matches!(e, Err(PolicyError::Format { .. })),
            "{name}: {e:?}"
        );
    }

    // Different architecture / size than required.
    let mut other = cfg.clone();
    other.architecture = Architecture::FilmC;
    let e = Policy::load_expecting(&good, &other);
    assert!(
        matches!(e, Err(PolicyError::ConfigMismatch { .. })),
        "{e:?}"
    );
    let mut wider = cfg.clone();
    wider.hidden = 16;
    assert!(matches!(
        Policy::load_expecting(&good, &wider),
        Err(PolicyError::ConfigMismatch { .. })
    ));

    // A file with a tensor missing / misshapen / no metadata, written with the raw helpers.
    let f = ucnc_policies::load_tensors(&good).map_err(candle_core::Error::from)?;
    let mut tensors: Vec<(String, candle_core::Tensor)> = f.tensors.clone().into_iter().collect();
    tensors.retain(|(n, _)| n != "fc2.bias");
    let missing = dir.path().join("missing.safetensors");
    ucnc_policies::save_tensors(&missing, &tensors, f.metadata.clone())
        .map_err(candle_core::Error::from)?;
    let e = Policy::load(&missing);
    assert!(
        matches!(&e, Err(PolicyError::MissingTensor { name, .. }) if name == "fc2.bias"),
        "{e:?}"
    );
    let msg = e.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(msg.contains("missing tensor `fc2.bias`"), "{msg}");

    // Load the film*-c file as if it were naive-c: fc1 shapes agree, FiLM tensors are extra.
    let mut meta = f.metadata.clone();
    let mut naive = cfg.clone();
    naive.architecture = Architecture::NaiveC;
    meta.insert(
        "config".into(),
        serde_json::to_string(&naive).unwrap_or_default(),
    );
    let relabeled = dir.path().join("relabeled.safetensors");
    let all: Vec<(String, candle_core::Tensor)> = f.tensors.clone().into_iter().collect();
    ucnc_policies::save_tensors(&relabeled, &all, meta).map_err(candle_core::Error::from)?;
    let e = Policy::load(&relabeled);
    assert!(
        matches!(e, Err(PolicyError::UnexpectedTensor { .. })),
        "{e:?}"
    );

    // A wider config in the metadata than the tensors: shape error.
    let mut meta = f.metadata.clone();
    meta.insert(
        "config".into(),
        serde_json::to_string(&wider).unwrap_or_default(),
    );
    let misshapen = dir.path().join("misshapen.safetensors");
    ucnc_policies::save_tensors(&misshapen, &all, meta).map_err(candle_core::Error::from)?;
    let e = Policy::load(&misshapen);
    assert!(matches!(e, Err(PolicyError::TensorShape { .. })), "{e:?}");

    let nometa = dir.path().join("nometa.safetensors");
    ucnc_policies::save_tensors(&nometa, &all, Default::default())
        .map_err(candle_core::Error::from)?;
    assert!(matches!(
        Policy::load(&nometa),
        Err(PolicyError::Metadata { .. })
    ));
    Ok(())
}
