//! Robustness evaluation: fly a policy on its conditioning grid with the simulated robot
//! wrong in known ways (a [`PerturbationSet`]), and compare each case with the nominal model.
//!
//! A perturbation set is a TOML file of cases; each case describes the real robot relative to
//! the model the policy was trained on ([`quadsim::perturb`]): a model error (plant factors),
//! a command latency and observation noise. Each case *replaces* those three settings of the
//! policy's environment (anything else, track and parameters included, stays as trained).
//!
//! ```toml
//! [[case]]
//! name = "body-x drag x2"
//! model_error = { residual = { fx = 2.0 } }
//!
//! [[case]]
//! name = "latency 20 ms"
//! action_latency_steps = 20
//! ```
//!
//! A case can also be *described*: [`CaseTarget::Airframe`] writes the same factors into the
//! airframe (`[params]`: mass, inertia, thrust and torque coefficients, motor time constant,
//! rate gains, residual), so the simulator, the rate controller, the thrust adaptation and
//! the action mapping all know the truth. That is what a team does when it writes its own
//! robot into `env.toml`; a correct description should never fly worse than the same robot
//! left unmodelled ([`CaseTarget::Plant`]).
//!
//! Figures per case and policy ([`CaseSummary`]): points crashed (of the grid), points timed
//! out, and the lap-time change against the same policy's nominal flight at the same point,
//! `100 (t_case / t_nominal - 1)` %, averaged (and maximised) over the points both complete.

use crate::eval::{eval_point, mean, Actor, FlightSettings, FlightSummary};
use crate::RacingError;
use quadsim::{EnvConfig, ModelError, ObservationNoise, PlantFactors, QuadParams};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One way the robot differs from the model. See the module docs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Perturbation {
    /// Name in tables and plots.
    pub name: String,
    /// Plant factors. Default none.
    #[serde(default)]
    pub model_error: ModelError,
    /// Command latency (physics steps). Default 0.
    #[serde(default)]
    pub action_latency_steps: usize,
    /// Observation noise. Default none.
    #[serde(default)]
    pub observation_noise: ObservationNoise,
}

/// Where a case's model error goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CaseTarget {
    /// The plant alone: the robot differs from the model the flight stack knows
    /// (`model_error`).
    Plant,
    /// The described airframe: the model itself is the robot (`[params]`), every component
    /// knows it.
    Airframe,
}

impl CaseTarget {
    /// The suffix of a case name under this target in tables (`""` or `" (described)"`).
    pub fn suffix(self) -> &'static str {
        match self {
            CaseTarget::Plant => "",
            CaseTarget::Airframe => " (described)",
        }
    }
}

impl Perturbation {
    /// The nominal case: the model is right.
    pub fn nominal() -> Self {
        Self {
            name: "nominal".into(),
            model_error: ModelError::default(),
            action_latency_steps: 0,
            observation_noise: ObservationNoise::default(),
        }
    }

    /// `base` with this case's model error, latency and noise (training randomization off).
    pub fn apply(&self, base: &EnvConfig) -> EnvConfig {
        EnvConfig {
            model_error: self.model_error.clone(),
            action_latency_steps: self.action_latency_steps,
            observation_noise: self.observation_noise,
            ..base.without_randomization()
        }
    }

    /// `base` with this case applied to `target`: [`Self::apply`] for the plant; for the
    /// airframe, `[params]` become the plant this case's factors make of `base.params` (rate
    /// gains included, through [`crate::airframe::describe`], so the policy's action scale and
    /// reference drag stay its own) and the model error is none, latency and noise as in
    /// [`Self::apply`].
    pub fn apply_to(&self, base: &EnvConfig, target: CaseTarget) -> EnvConfig {
        let env = self.apply(base);
        if target == CaseTarget::Plant {
            return env;
        }
        let (plant, ctrl) = PlantFactors::from_model_error(&self.model_error).apply(&base.params);
        // described as `racing::airframe` describes any airframe: the policy's own figures
        // (action scale, reference drag) kept, computed from `base` where it records none
        let mut env = crate::airframe::describe(
            &env,
            QuadParams {
                rate_gains: ctrl.rate_gains,
                ..plant
            },
        );
        env.model_error = ModelError::default();
        env
    }
}

/// A list of [`Perturbation`]s, TOML `[[case]]` tables.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerturbationSet {
    /// The cases, in table order.
    #[serde(rename = "case")]
    pub cases: Vec<Perturbation>,
}

impl PerturbationSet {
    /// Reads and checks a perturbation set: at least one case, unique non-empty names, and
    /// every case valid on `base` (errors name the case and the field).
    pub fn from_toml_file(path: &Path, base: &EnvConfig) -> Result<Self, RacingError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| RacingError::Input(format!("reading {}: {e}", path.display())))?;
        let set: Self = toml::from_str(&text)
            .map_err(|e| RacingError::Input(format!("parsing {}: {e}", path.display())))?;
        set.validate(base)
            .map_err(|e| RacingError::Input(format!("{}: {e}", path.display())))?;
        Ok(set)
    }

    /// See [`Self::from_toml_file`].
    pub fn validate(&self, base: &EnvConfig) -> Result<(), RacingError> {
        if self.cases.is_empty() {
            return Err(RacingError::Input(
                "no [[case]] in the perturbation set".into(),
            ));
        }
        let mut seen = std::collections::HashSet::new();
        for c in &self.cases {
            if c.name.trim().is_empty() {
                return Err(RacingError::Input("a case has an empty name".into()));
            }
            if !seen.insert(c.name.as_str()) {
                return Err(RacingError::Input(format!(
                    "case name `{}` appears twice",
                    c.name
                )));
            }
            for target in [CaseTarget::Plant, CaseTarget::Airframe] {
                c.apply_to(base, target).validate().map_err(|e| {
                    RacingError::Input(format!("case `{}`{}: {e}", c.name, target.suffix()))
                })?;
            }
        }
        Ok(())
    }
}

/// The flights of one case: one [`FlightSummary`] per grid point, grid order.
#[derive(Clone, Debug)]
pub struct CaseFlights {
    /// The case (its name carries the target's [`CaseTarget::suffix`]).
    pub case: Perturbation,
    /// Where the case's model error went.
    pub target: CaseTarget,
    /// One flight per grid point.
    pub flights: Vec<FlightSummary>,
}

/// Flies `grid` under the nominal model and under every case for every target, in that
/// order (case by case, the targets in `targets`' order; all flights in parallel); the
/// nominal flights come first in the result.
pub fn fly_cases<A: Actor>(
    base: &EnvConfig,
    set: &PerturbationSet,
    targets: &[CaseTarget],
    grid: &[Vec<f32>],
    settings: &FlightSettings,
    make_actor: &(dyn Fn() -> A + Sync),
) -> Result<Vec<CaseFlights>, RacingError> {
    let mut cases = vec![(Perturbation::nominal(), CaseTarget::Plant)];
    for c in &set.cases {
        for &t in targets {
            let mut named = c.clone();
            named.name.push_str(t.suffix());
            cases.push((named, t));
        }
    }
    let envs: Vec<EnvConfig> = cases.iter().map(|(c, t)| c.apply_to(base, *t)).collect();
    let jobs: Vec<(usize, usize)> = (0..cases.len())
        .flat_map(|c| (0..grid.len()).map(move |p| (c, p)))
        .collect();
    let flights: Vec<FlightSummary> = jobs
        .par_iter()
        .map(|&(c, p)| eval_point(&envs[c], &grid[p], &mut make_actor(), settings))
        .collect::<Result<_, _>>()?;
    let mut it = flights.into_iter();
    Ok(cases
        .into_iter()
        .map(|(case, target)| CaseFlights {
            case,
            target,
            flights: it.by_ref().take(grid.len()).collect(),
        })
        .collect())
}

/// One case flown both ways where the described airframe did worse: grid points that crashed
/// or timed out described but raced with the same robot unmodelled.
#[derive(Clone, Debug, PartialEq)]
pub struct DescribedWorse {
    /// The case's name (without suffix).
    pub name: String,
    /// The conditioning of each such point.
    pub points: Vec<Vec<f32>>,
}

/// For every case flown with both targets (in [`fly_cases`]' order), the points that a
/// correct description loses: not raced described, raced unmodelled. Cases without such a
/// point are left out, so an empty result means the description never hurt.
pub fn described_worse(flown: &[CaseFlights]) -> Vec<DescribedWorse> {
    let raced = |f: &FlightSummary| !f.crashed && !f.timed_out;
    let mut out = Vec::new();
    for d in flown.iter().filter(|c| c.target == CaseTarget::Airframe) {
        let base = d.case.name.trim_end_matches(CaseTarget::Airframe.suffix());
        let Some(u) = flown
            .iter()
            .find(|c| c.target == CaseTarget::Plant && c.case.name == base)
        else {
            continue;
        };
        let points: Vec<Vec<f32>> = d
            .flights
            .iter()
            .zip(&u.flights)
            .filter(|(fd, fu)| !raced(fd) && raced(fu))
            .map(|(fd, _)| fd.cond.clone())
            .collect();
        if !points.is_empty() {
            out.push(DescribedWorse {
                name: base.to_string(),
                points,
            });
        }
    }
    out
}

/// The figures of one case against the nominal flights of the same policy.
#[derive(Clone, Debug, PartialEq)]
pub struct CaseSummary {
    /// Case name.
    pub name: String,
    /// Grid points flown.
    pub points: usize,
    /// Points that crashed.
    pub crashed: usize,
    /// Points that ran out of time without crashing.
    pub timed_out: usize,
    /// Mean lap-time change (%) over the points both this case and the nominal completed;
    /// NaN if none.
    pub mean_change_pct: f64,
    /// Largest lap-time change (%) over the same points; NaN if none.
    pub max_change_pct: f64,
}

impl CaseSummary {
    /// Whether every point was raced (no crash, no timeout).
    pub fn all_raced(&self) -> bool {
        self.crashed == 0 && self.timed_out == 0
    }
}

/// Lap-time change of each flight against the nominal flight at the same point (%), NaN
/// where either has no complete lap or either crashed.
pub fn lap_time_changes(nominal: &[FlightSummary], case: &[FlightSummary]) -> Vec<f64> {
    nominal
        .iter()
        .zip(case)
        .map(|(n, c)| {
            let ok = |f: &FlightSummary| !f.crashed && f.mean_lap_time.is_finite();
            if ok(n) && ok(c) {
                100.0 * (c.mean_lap_time / n.mean_lap_time - 1.0)
            } else {
                f64::NAN
            }
        })
        .collect()
}

/// Summarizes every case of `flown` (whose first entry is the nominal one).
pub fn summarize(flown: &[CaseFlights]) -> Vec<CaseSummary> {
    let Some(nominal) = flown.first() else {
        return Vec::new();
    };
    flown
        .iter()
        .map(|cf| {
            let d: Vec<f64> = lap_time_changes(&nominal.flights, &cf.flights)
                .into_iter()
                .filter(|x| x.is_finite())
                .collect();
            CaseSummary {
                name: cf.case.name.clone(),
                points: cf.flights.len(),
                crashed: cf.flights.iter().filter(|f| f.crashed).count(),
                timed_out: cf
                    .flights
                    .iter()
                    .filter(|f| !f.crashed && f.timed_out)
                    .count(),
                mean_change_pct: mean(&d),
                max_change_pct: d.iter().copied().fold(f64::NAN, f64::max),
            }
        })
        .collect()
}

/// A markdown table of several policies' summaries side by side (rows: cases; columns per
/// policy: crashed / points, mean and max lap-time change).
pub fn markdown_table(policies: &[(String, Vec<CaseSummary>)]) -> String {
    let mut s = String::from("| case |");
    let mut rule = String::from("|---|");
    for (p, _) in policies {
        s.push_str(&format!(
            " {p}: crashed | {p}: mean lap-time change | {p}: max |"
        ));
        rule.push_str("---:|---:|---:|");
    }
    s.push('\n');
    s.push_str(&rule);
    s.push('\n');
    let rows = policies.first().map_or(0, |(_, v)| v.len());
    for i in 0..rows {
        s.push_str(&format!("| {} |", policies[0].1[i].name));
        for (_, sums) in policies {
            let c = &sums[i];
            let pct = |x: f64| {
                if x.is_finite() {
                    format!("{x:+.2} %")
                } else {
                    "-".into()
                }
            };
            let crashed = if c.timed_out > 0 {
                format!("{}/{} (+{} timeout)", c.crashed, c.points, c.timed_out)
            } else {
                format!("{}/{}", c.crashed, c.points)
            };
            s.push_str(&format!(
                " {crashed} | {} | {} |",
                pct(c.mean_change_pct),
                pct(c.max_change_pct)
            ));
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flight(t: f64, crashed: bool) -> FlightSummary {
        FlightSummary {
            cond: vec![3.0],
            lap_times: if t.is_finite() { vec![t] } else { vec![] },
            mean_lap_time: t,
            crashed,
            crash: None,
            timed_out: !t.is_finite() && !crashed,
            max_speed: 0.0,
            max_accel: 0.0,
            mean_heading_error_deg: 0.0,
            mean_yaw_error_deg: 0.0,
            mean_heading_floor_deg: 0.0,
            flight_time: 1.0,
        }
    }

    #[test]
    fn changes_and_summary_by_hand() {
        let nominal = vec![flight(10.0, false), flight(8.0, false), flight(6.0, false)];
        let case = vec![
            flight(10.5, false),
            flight(7.6, false),
            flight(f64::NAN, true),
        ];
        let d = lap_time_changes(&nominal, &case);
        assert!((d[0] - 5.0).abs() < 1e-12 && (d[1] + 5.0).abs() < 1e-12 && d[2].is_nan());
        let flown = vec![
            CaseFlights {
                case: Perturbation::nominal(),
                target: CaseTarget::Plant,
                flights: nominal,
            },
            CaseFlights {
                case: Perturbation {
                    name: "heavy".into(),
                    ..Perturbation::nominal()
                },
                target: CaseTarget::Plant,
                flights: case,
            },
        ];
        let s = summarize(&flown);
        assert_eq!(s[0].mean_change_pct, 0.0);
        assert!(s[0].all_raced());
        assert_eq!((s[1].crashed, s[1].timed_out, s[1].points), (1, 0, 3));
        assert!(s[1].mean_change_pct.abs() < 1e-12);
        assert!((s[1].max_change_pct - 5.0).abs() < 1e-12);
        let t = markdown_table(&[("a".into(), s)]);
        assert!(t.contains("| heavy | 1/3 | +0.00 % | +5.00 % |"), "{t}");
    }

    #[test]
    fn cases_replace_the_three_settings_and_drop_randomization() {
        let mut base = EnvConfig::default();
        base.randomization.mass = [0.9, 1.1];
        base.action_latency_steps = 4;
        let c = Perturbation {
            name: "x".into(),
            model_error: ModelError {
                mass: 1.1,
                ..ModelError::default()
            },
            action_latency_steps: 20,
            observation_noise: ObservationNoise::default(),
        };
        let e = c.apply(&base);
        assert_eq!(e.model_error.mass, 1.1);
        assert_eq!(e.action_latency_steps, 20);
        assert!(!e.randomization.is_active());
        assert_eq!(Perturbation::nominal().apply(&base).action_latency_steps, 0);
    }

    #[test]
    fn a_described_case_flies_the_same_plant_with_the_model_told() {
        let base = EnvConfig::default();
        let c = Perturbation {
            name: "x".into(),
            model_error: ModelError {
                mass: 1.1,
                inertia: [0.8, 1.0, 1.2],
                thrust_coeff: 0.95,
                rate_gains: [1.2, 1.0, 1.0],
                residual: quadsim::perturb::ResidualScale {
                    fx: 0.0,
                    ..Default::default()
                },
                ..ModelError::default()
            },
            action_latency_steps: 7,
            observation_noise: ObservationNoise::default(),
        };
        // what flies: the plant's body, motors and residual, and the controller's gains
        let flown = |e: &EnvConfig| {
            let (plant, ctrl) = PlantFactors::from_model_error(&e.model_error).apply(&e.params);
            QuadParams {
                rate_gains: ctrl.rate_gains,
                ..plant
            }
        };
        let unmodelled = c.apply_to(&base, CaseTarget::Plant);
        let described = c.apply_to(&base, CaseTarget::Airframe);
        assert_eq!(unmodelled, c.apply(&base));
        // the same robot flies ...
        assert_eq!(flown(&described), flown(&unmodelled));
        // ... and the flight stack knows it: no model error, the model is the plant
        assert!(described.model_error.is_identity());
        assert_eq!(described.params, flown(&described));
        assert_eq!(described.params.mass, 1.1 * base.params.mass);
        assert_eq!(described.params.inertia[2], 1.2 * base.params.inertia[2]);
        assert_eq!(
            described.params.rate_gains[0],
            1.2 * base.params.rate_gains[0]
        );
        assert_eq!(described.params.residual.fx, [0.0; 5]);
        assert_eq!(described.params.residual.fy, base.params.residual.fy);
        assert_eq!(described.action_latency_steps, 7);
        described.validate().unwrap();
    }

    #[test]
    fn described_worse_lists_points_lost_by_the_description_only() {
        let raced = flight(8.0, false);
        let crashed = flight(f64::NAN, true);
        let case = |name: &str, target, flights| CaseFlights {
            case: Perturbation {
                name: name.into(),
                ..Perturbation::nominal()
            },
            target,
            flights,
        };
        let mut p = [raced.clone(), crashed.clone(), raced.clone()];
        p[2].cond = vec![4.0];
        let flown = vec![
            case("nominal", CaseTarget::Plant, vec![raced.clone(); 3]),
            case(
                "a",
                CaseTarget::Plant,
                vec![raced.clone(), crashed.clone(), crashed.clone()],
            ),
            case(
                "a (described)",
                CaseTarget::Airframe,
                vec![raced.clone(), crashed.clone(), p[2].clone()],
            ),
            case(
                "b",
                CaseTarget::Plant,
                vec![raced.clone(), raced.clone(), raced.clone()],
            ),
            case("b (described)", CaseTarget::Airframe, p.to_vec()),
        ];
        // a: described is better or equal everywhere; b: point 1 lost by the description
        let w = described_worse(&flown);
        assert_eq!(
            w,
            vec![DescribedWorse {
                name: "b".into(),
                points: vec![vec![3.0]]
            }]
        );
    }

    #[test]
    fn bad_sets_are_errors_naming_the_case() {
        let base = EnvConfig::default();
        let parse = |s: &str| -> Result<(), String> {
            let set: PerturbationSet = toml::from_str(s).map_err(|e| e.to_string())?;
            set.validate(&base).map_err(|e| e.to_string())
        };
        assert!(parse("").is_err());
        assert!(parse("[[case]]\nname = \"a\"\n[[case]]\nname = \"a\"")
            .unwrap_err()
            .contains("twice"));
        let e = parse("[[case]]\nname = \"neg\"\nmodel_error = { mass = -1.0 }").unwrap_err();
        assert!(e.contains("neg") && e.contains("model_error.mass"), "{e}");
        assert!(parse("[[case]]\nname = \"a\"\nmass = 1.0").is_err());
        parse("[[case]]\nname = \"ok\"\naction_latency_steps = 20").unwrap();
    }

    #[test]
    fn the_shipped_perturbation_set_parses() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/perturbations.toml");
        let set = PerturbationSet::from_toml_file(&p, &EnvConfig::default()).unwrap();
        assert!(set.cases.len() >= 16);
    }
}
