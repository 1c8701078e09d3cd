//! The observation layout (`ObservationLayout`) is the one description of the observation:
//! for every combination of the observation options the writer fills exactly its floats, and
//! each named block holds what the layout says it holds; the layout's blocks, text, serde
//! form and differences.

use nalgebra::Vector3;
use std::ops::Range;
use ucnc_quadsim::math::{rotate_inv, rotation_matrix};
use ucnc_quadsim::observation::HISTORY_ENTRY;
use ucnc_quadsim::*;

/// Every combination of the observation options (history 0, 1 and 3).
fn every_option() -> Vec<ObservationConfig> {
    let mut all = Vec::new();
    for gate in [GateEncoding::Center, GateEncoding::Corners] {
        for frame in [ObsFrame::World, ObsFrame::Body] {
            for bits in 0..32u8 {
                for history in [0, 1, 3] {
                    let t = |k: u8| {
                        if bits & (1 << k) != 0 {
                            Toggle::On
                        } else {
                            Toggle::Off
                        }
                    };
                    all.push(ObservationConfig {
                        gate,
                        frame,
                        next_next: t(0),
                        body_rates: t(1),
                        previous_action: t(2),
                        airframe: t(3),
                        latency: t(4),
                        history,
                    });
                }
            }
        }
    }
    all
}

/// An env on `o`, a few steps into an episode with a non-zero last action (the drone turning
/// and moving, so no block is zero by accident).
fn flown(o: &ObservationConfig) -> RaceEnv {
    let cfg = EnvConfig {
        observation: o.clone(),
        ..EnvConfig::default()
    };
    let mut env = RaceEnv::new(cfg).unwrap();
    env.reset(5);
    for a in [
        [-0.4f32, 0.2, -0.1, 0.3],
        [-0.5, -0.1, 0.15, -0.2],
        [-0.45, 0.3, 0.05, 0.1],
    ] {
        env.step(&a);
    }
    env
}

fn close(got: &[f32], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = 1e-5 * (1.0 + w.abs());
        assert!(
            (f64::from(*g) - w).abs() < tol,
            "{what}[{i}]: {g} against {w}"
        );
    }
}

fn flat(vs: &[Vector3<f64>]) -> Vec<f64> {
    vs.iter().flat_map(|v| [v.x, v.y, v.z]).collect()
}

#[test]
fn the_writer_fills_exactly_the_layout_for_every_option_combination() {
    for o in every_option() {
        let env = flown(&o);
        let layout = env.observation_layout();
        assert_eq!(layout, &o.layout(), "{o:?}");
        assert_eq!(layout.dim(), o.dim());
        assert_eq!(env.obs_dim(), layout.dim(), "{o:?}");
        // a float not written stays NaN; one written past the end would panic
        let mut buf = vec![f32::NAN; layout.dim()];
        env.write_observation(&mut buf);
        assert!(buf.iter().all(|x| x.is_finite()), "{o:?}: {buf:?}");
        assert_eq!(env.observation(), buf);
        // the blocks tile the observation
        let mut at = 0;
        for b in layout.blocks() {
            assert_eq!(b.offset, at, "{o:?}\n{layout}");
            at += b.size;
        }
        assert_eq!(at, buf.len());
    }
}

#[test]
fn every_block_holds_what_the_layout_says() {
    for o in every_option() {
        let env = flown(&o);
        let layout = env.observation_layout();
        let obs = env.observation();
        let block = |name: &str| layout.range(name).map(|r| &obs[r]);
        let s = env.state();
        let q = &s.q_world_body;
        let r = rotation_matrix(q);
        close(
            block(ObsBlock::POSITION).unwrap(),
            s.pos_world.as_slice(),
            "position",
        );
        close(
            block(ObsBlock::VELOCITY).unwrap(),
            rotate_inv(q, &s.vel_world).as_slice(),
            "velocity",
        );
        let rows: Vec<f64> = (0..3)
            .flat_map(|i| (0..3).map(move |j| r[(i, j)]))
            .collect();
        close(block(ObsBlock::ATTITUDE).unwrap(), &rows, "attitude");
        match block(ObsBlock::BODY_RATES) {
            Some(w) => close(w, s.omega_body.as_slice(), "body_rates"),
            None => assert_eq!(o.body_rates, Toggle::Off),
        }
        let gates = &env.track().gates;
        let (g, g2) = (
            &gates[env.next_gate()],
            &gates[(env.next_gate() + 1) % gates.len()],
        );
        let shown = |v: Vector3<f64>| match o.frame {
            ObsFrame::World => v,
            ObsFrame::Body => rotate_inv(q, &v),
        };
        let (next, after): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = match o.gate {
            GateEncoding::Center => (
                vec![shown(g.center_vec() - s.pos_world)],
                vec![shown(g2.center_vec() - g.center_vec())],
            ),
            GateEncoding::Corners => (
                g.corners().iter().map(|c| shown(c - s.pos_world)).collect(),
                g2.corners()
                    .iter()
                    .zip(g.corners())
                    .map(|(c2, c)| shown(c2 - c))
                    .collect(),
            ),
        };
        let gate_block = layout.block(ObsBlock::NEXT_GATE).unwrap();
        assert_eq!(gate_block.frame, BlockFrame::from(o.frame));
        close(
            block(ObsBlock::NEXT_GATE).unwrap(),
            &flat(&next),
            "next_gate",
        );
        match block(ObsBlock::NEXT_NEXT_GATE) {
            Some(v) => close(v, &flat(&after), "next_next_gate"),
            None => assert_eq!(o.next_next, Toggle::Off),
        }
        match block(ObsBlock::PREVIOUS_ACTION) {
            Some(a) => assert_eq!(a, env.last_action()),
            None => assert_eq!(o.previous_action, Toggle::Off),
        }
        match block(ObsBlock::AIRFRAME) {
            Some(f) => close(
                f,
                &ucnc_quadsim::airframe_figures(&env.config().params),
                "airframe",
            ),
            None => assert_eq!(o.airframe, Toggle::Off),
        }
        match block(ObsBlock::LATENCY) {
            Some(l) => assert_eq!(l, [0.0]),
            None => assert_eq!(o.latency, Toggle::Off),
        }
        match block(ObsBlock::HISTORY) {
            Some(h) => {
                assert_eq!(h.len(), HISTORY_ENTRY * o.history);
                // newest entry first: the action chosen at the last step
                assert_eq!(&h[6..10], env.last_action());
            }
            None => assert_eq!(o.history, 0),
        }
    }
}

#[test]
fn the_vector_env_reports_its_layout_and_rows_of_its_length() {
    let cfg = EnvConfig {
        observation: ObservationConfig {
            gate: GateEncoding::Center,
            history: 2,
            ..ObservationConfig::default()
        },
        ..EnvConfig::default()
    };
    let env = RaceVecEnv::new(cfg.clone(), 3).unwrap();
    let layout = env.observation_layout();
    assert_eq!(layout, &cfg.observation.layout());
    assert_eq!(env.spec().obs_dim, layout.dim());
    assert_eq!(env.observations().len(), 3 * layout.dim());
    let text = layout.to_string();
    for b in layout.blocks() {
        assert!(text.contains(&b.name), "{text}");
    }
    assert!(text.contains("history"), "{text}");
}

/// The sizes the type docs give, counted by hand (the formula `dim` had before the
/// layout).
fn counted(o: &ObservationConfig) -> usize {
    let g = match o.gate {
        GateEncoding::Center => 3,
        GateEncoding::Corners => 12,
    };
    let on = |t: Toggle| usize::from(t == Toggle::On);
    15 + g
        + 3 * on(o.body_rates)
        + g * on(o.next_next)
        + 4 * on(o.previous_action)
        + 9 * on(o.airframe)
        + on(o.latency)
        + HISTORY_ENTRY * o.history
}

#[test]
fn blocks_are_contiguous_from_zero_and_add_up_to_dim() {
    for o in every_option() {
        let l = o.layout();
        let mut at = 0;
        for b in l.blocks() {
            assert_eq!(b.offset, at, "{o:?}: {l}");
            assert!(b.size > 0, "{o:?}: empty block {}", b.name);
            at += b.size;
        }
        assert_eq!(l.dim(), at);
        assert_eq!(l.dim(), counted(&o), "{o:?}");
        assert_eq!(o.dim(), l.dim());
    }
}

#[test]
fn blocks_are_present_exactly_where_switched_on() {
    for o in every_option() {
        let l = o.layout();
        let has = |n: &str| l.block(n).is_some();
        assert!(has(ObsBlock::POSITION) && has(ObsBlock::VELOCITY) && has(ObsBlock::ATTITUDE));
        assert!(has(ObsBlock::NEXT_GATE));
        assert_eq!(has(ObsBlock::BODY_RATES), o.body_rates == Toggle::On);
        assert_eq!(has(ObsBlock::NEXT_NEXT_GATE), o.next_next == Toggle::On);
        assert_eq!(
            has(ObsBlock::PREVIOUS_ACTION),
            o.previous_action == Toggle::On
        );
        assert_eq!(has(ObsBlock::AIRFRAME), o.airframe == Toggle::On);
        assert_eq!(has(ObsBlock::LATENCY), o.latency == Toggle::On);
        assert_eq!(has(ObsBlock::HISTORY), o.history > 0);
        let gate = l.block(ObsBlock::NEXT_GATE).unwrap();
        assert_eq!(gate.frame, BlockFrame::from(o.frame));
        assert_eq!(
            gate.offset,
            if o.body_rates == Toggle::On { 18 } else { 15 }
        );
    }
}

#[test]
fn the_default_layout_is_the_documented_table() {
    let l = ObservationConfig::default().layout();
    let got: Vec<(&str, Range<usize>)> = l
        .blocks()
        .iter()
        .map(|b| (b.name.as_str(), b.range()))
        .collect();
    assert_eq!(
        got,
        [
            ("position", 0..3),
            ("velocity", 3..6),
            ("attitude", 6..15),
            ("body_rates", 15..18),
            ("next_gate", 18..30),
            ("next_next_gate", 30..42),
            ("previous_action", 42..46),
        ]
    );
    let text = l.describe();
    assert!(text.starts_with("observation layout, 46 floats:"), "{text}");
    assert!(
        text.contains("18..30") && text.contains("4 inner corners"),
        "{text}"
    );
    assert_eq!(text.lines().count(), 8);
    assert_eq!(ObservationConfig::paper().dim(), 18);
}

#[test]
fn layouts_roundtrip_through_serde_and_bad_ones_are_refused() {
    for o in every_option() {
        let l = o.layout();
        let json = serde_json::to_string(&l).unwrap();
        let back: ObservationLayout = serde_json::from_str(&json).unwrap();
        assert_eq!(back, l);
        assert_eq!(
            toml::from_str::<ObservationLayout>(&toml::to_string(&l).unwrap()).unwrap(),
            l
        );
    }
    // a gap between two blocks, and a block twice
    for (bad, want) in [
        (
            r#"{"blocks":[{"name":"position","offset":0,"size":3,"frame":"world"},
            {"name":"velocity","offset":4,"size":3,"frame":"body"}]}"#,
            "`velocity` starts at 4, expected 3",
        ),
        (
            r#"{"blocks":[{"name":"position","offset":0,"size":3,"frame":"world"},
            {"name":"position","offset":3,"size":3,"frame":"world"}]}"#,
            "twice",
        ),
    ] {
        let e = serde_json::from_str::<ObservationLayout>(bad)
            .unwrap_err()
            .to_string();
        assert!(e.contains(want), "{e}");
    }
}

/// A change of one observation option.
type Change = fn(&mut ObservationConfig);

#[test]
fn the_difference_names_the_block() {
    let d = ObservationConfig::default();
    let l = d.layout();
    assert_eq!(l.difference(&l), None);
    // the default with one option changed -> what the difference says
    let cases: [(Change, &[&str]); 3] = [
        (
            |o| o.frame = ObsFrame::Body,
            &["`next_gate`", "world frame", "body frame"],
        ),
        (
            |o| o.gate = GateEncoding::Center,
            &["`next_gate`: 12 floats at 18"],
        ),
        (
            |o| o.history = 2,
            &["`history` is only in the other layout"],
        ),
    ];
    for (change, want) in cases {
        let mut other = d.clone();
        change(&mut other);
        let e = l.difference(&other.layout()).unwrap();
        assert!(want.iter().all(|w| e.contains(w)), "{e}");
    }
    let hist = ObservationConfig { history: 2, ..d };
    let e = hist.layout().difference(&l).unwrap();
    assert!(e.contains("`history` is missing"), "{e}");
}
