//! Replay tool and bad-input handling: every malformed CSV / TOML gives an error, never a panic.

use approx::assert_relative_eq;
use nalgebra::{Vector3, Vector4};
use proptest::prelude::*;
use ucnc_quadsim::replay::{parse_commands, ReplayMode};
use ucnc_quadsim::*;

mod common;
use common::{hover_csv, replay_csv};

fn csv_line_of(src: &str, mode: ReplayMode) -> u64 {
    match parse_commands(src.as_bytes(), mode) {
        Err(QuadsimError::Csv { line, .. }) => line,
        other => panic!("expected a CSV error, got {other:?}"),
    }
}

#[test]
fn malformed_csv_reports_the_line() {
    let m = ReplayMode::Motors;
    assert_eq!(csv_line_of("t,a,b,c,d\n0,1,1,1,1\n", m), 1);
    assert_eq!(
        csv_line_of("t,omega1,omega2,omega3,omega4\n0,1,1,1,1\n0.1,1,x,1,1\n", m),
        3
    );
    assert_eq!(
        csv_line_of(
            "t,omega1,omega2,omega3,omega4\n0,1,1,1,1\n0.1,1,1,1,1\n0.1,1,1,1,1\n",
            m
        ),
        4
    );
    assert_eq!(
        csv_line_of("t,omega1,omega2,omega3,omega4\n0,1,1,1\n", m),
        2
    );
    assert_eq!(
        csv_line_of("t,omega1,omega2,omega3,omega4\n0,1,-1,1,1\n", m),
        2
    );
    assert_eq!(
        csv_line_of("t,omega1,omega2,omega3,omega4\n0,1,nan,1,1\n", m),
        2
    );
    assert_eq!(csv_line_of("t,omega1,omega2,omega3,omega4\n", m), 1);
    assert_eq!(
        csv_line_of("t,thrust,wx,wy,wz\n0,-1,0,0,0\n", ReplayMode::Ctbr),
        2
    );
    // the motors header is not the ctbr header
    assert_eq!(
        csv_line_of(
            "t,omega1,omega2,omega3,omega4\n0,1,1,1,1\n",
            ReplayMode::Ctbr
        ),
        1
    );
    let e = parse_commands(
        "t,omega1,omega2,omega3,omega4\n0,1,1,1,1\n0.1,1,x,1,1\n".as_bytes(),
        m,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("line 3") && e.contains("omega2"), "{e}");
}

#[test]
fn hover_replay_stays_put_and_ctbr_matches_the_closed_loop() {
    let p = QuadParams::default();
    let w = p.hover_motor_speed();
    let quad = Quadrotor::new(p.clone()).unwrap();
    let out = replay_csv(
        &quad,
        &hover_csv(w, &[0.0, 0.5, 1.0]),
        ReplayMode::Motors,
        1e-3,
    )
    .unwrap();
    assert_eq!(out.len(), 3);
    assert_eq!(out[2].0, 1.0);
    assert_relative_eq!(out[2].1.pos_world, Vector3::zeros(), epsilon = 1e-9);

    // ctbr: 0.3 s of a roll-rate command equals 300 manual controller steps
    let src = "t,thrust,wx,wy,wz\n0,12.0,2.0,0,0\n0.3,12.0,2.0,0,0\n";
    let out = replay_csv(&quad, src, ReplayMode::Ctbr, 1e-3).unwrap();
    let mut s = InitialState::default().to_state(&p);
    for _ in 0..300 {
        quad.step_ctbr(&mut s, 12.0, &Vector3::new(2.0, 0.0, 0.0), 1e-3);
    }
    assert_relative_eq!(out[1].1.pos_world, s.pos_world, epsilon = 1e-12);
    assert_relative_eq!(out[1].1.omega_body, s.omega_body, epsilon = 1e-12);
    assert!(s.omega_body.x > 1.5);
    // uneven interval: 0.0105 s is split in 11 equal steps
    let out = replay_csv(
        &quad,
        &hover_csv(w, &[0.0, 0.0105]),
        ReplayMode::Motors,
        1e-3,
    )
    .unwrap();
    let mut s = InitialState::default().to_state(&p);
    for _ in 0..11 {
        quad.step(&mut s, &Vector4::repeat(w), 0.0105 / 11.0);
    }
    assert_eq!(out[1].1, s);
}

#[test]
fn track_and_params_files_errors() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("none.toml");
    assert!(matches!(
        Track::from_toml_file(&missing),
        Err(QuadsimError::Io { .. })
    ));
    assert!(matches!(
        QuadParams::from_toml_file(&missing),
        Err(QuadsimError::Io { .. })
    ));
    let f = dir.path().join("t.toml");
    std::fs::write(
        &f,
        "name = \"x\"\n[[gates]]\ncenter = [0.0, 0.0]\nheading_deg = 0.0\n",
    )
    .unwrap();
    let e = Track::from_toml_file(&f).unwrap_err().to_string();
    assert!(e.contains("t.toml"), "{e}");
    // a valid file round-trips
    let t = Track::split_s();
    std::fs::write(&f, toml::to_string(&t).unwrap()).unwrap();
    assert_eq!(Track::from_toml_file(&f).unwrap(), t);
}

const VALID_TRACK: &str = "name = \"a\"\n[[gates]]\ncenter = [0.0, 0.0, 1.0]\nheading_deg = 0.0\n[[gates]]\ncenter = [4.0, 0.0, 1.0]\nheading_deg = 90.0\nopening = 1.0\n[start]\nposition = [0.0, -2.0, 0.5]\nyaw_deg = 0.0\n[world_box]\nmin = [-5.0, -5.0, 0.0]\nmax = [5.0, 5.0, 5.0]\n";

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// Arbitrary bytes never panic any parser.
    #[test]
    fn garbage_never_panics(s in "\\PC{0,200}") {
        let _ = Track::from_toml_str(&s);
        let _ = QuadParams::from_toml_str(&s);
        let _ = EnvConfig::from_toml_str(&s);
        let _ = parse_commands(s.as_bytes(), ReplayMode::Motors);
        let _ = parse_commands(format!("t,thrust,wx,wy,wz\n{s}").as_bytes(), ReplayMode::Ctbr);
    }

    /// A valid track with one number replaced by an arbitrary float either loads (and then
    /// validates) or errors; no panic, and NaN / infinities are always rejected.
    #[test]
    fn corrupted_track_numbers_error_or_validate(idx in 0usize..19, x in prop::num::f64::ANY) {
        let mut k = 0;
        let mut out = String::new();
        for tok in VALID_TRACK.split_inclusive([',', '[', ']', '\n', '=']) {
            let t = tok.trim_end_matches([',', ']', '\n']);
            if t.trim().parse::<f64>().is_ok() {
                if k == idx {
                    let rest = &tok[t.len()..];
                    let lit = if x.is_nan() { "nan".to_string() } else if x.is_infinite() { if x > 0.0 { "inf".into() } else { "-inf".into() } } else { format!("{x:?}") };
                    out.push_str(&format!(" {lit}{rest}"));
                    k += 1;
                    continue;
                }
                k += 1;
            }
            out.push_str(tok);
        }
        prop_assert_eq!(k, 19, "the valid track has 19 numbers");
        if let Ok(t) = Track::from_toml_str(&out) {
            prop_assert!(t.validate().is_ok());
            prop_assert!(x.is_finite());
        }
    }
}

#[test]
fn env_config_file_resolves_relative_track_path() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("t.toml"), VALID_TRACK).unwrap();
    let cfg = dir.path().join("env.toml");
    std::fs::write(
        &cfg,
        "track = { file = \"t.toml\" }\nepisode_time_limit = 5.0\n",
    )
    .unwrap();
    let c = EnvConfig::from_toml_file(&cfg).unwrap();
    let env = RaceEnv::new(c).unwrap();
    assert_eq!(env.track().gates.len(), 2);
    // a bad track inside names the track field
    std::fs::write(
        dir.path().join("t.toml"),
        VALID_TRACK.replace("opening = 1.0", "opening = -1.0"),
    )
    .unwrap();
    let e = EnvConfig::from_toml_file(&cfg).unwrap_err().to_string();
    assert!(e.contains("track.gates[1].opening"), "{e}");
}
