//! Open-loop replay of recorded commands (the `quadsim-replay` tool).
//!
//! Input CSV, header required, commands held from their row's time until the next row's:
//! * [`ReplayMode::Motors`]: `t,omega1,omega2,omega3,omega4`, commanded motor speeds (rad/s,
//!   `>= 0`, clamped to the motor range by the dynamics), rotor order and spin directions of
//!   [`crate::params`];
//! * [`ReplayMode::Ctbr`]: `t,thrust,wx,wy,wz`, mass-normalized collective thrust (m/s^2,
//!   `>= 0`) and body-rate set-point (rad/s), tracked by the low-level controller at every
//!   physics step.
//!
//! Times (s) must be finite and strictly increasing. Output: one row per input time,
//! `t,px,py,pz,qw,qx,qy,qz,vx,vy,vz,wx,wy,wz,o1,o2,o3,o4` (world position m, unit quaternion
//! world-from-body, world velocity m/s, body rates rad/s, motor speeds rad/s); the first row
//! is the initial state, the state at `t_k+1` results from holding row `k`'s command, so the
//! last row's command is never applied. Each interval is integrated in `ceil(dt_k / dt)`
//! equal RK4 steps no longer than `dt`.
//!
//! The replay's setup ([`ReplaySetup`]) is a [`QuadParams`] TOML file with an optional
//! `[initial]` table ([`InitialState`]); the command line lives in the `quadsim-replay`
//! binary of the `racing-cli` crate, so this library needs no CLI dependency.

use crate::dynamics::{QuadState, Quadrotor};
use crate::error::{check_finite, check_finite_slice, invalid, QuadsimError, Result};
use crate::math::normalize;
use crate::params::QuadParams;
use nalgebra::{Quaternion, Vector3, Vector4};
use serde::{Deserialize, Serialize};
use std::io::{Read, Write};
use std::path::Path;

/// Initial state of a replay: the `[initial]` table of a replay setup file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InitialState {
    /// World position `p` (m). Default origin.
    pub position: [f64; 3],
    /// World-from-body unit quaternion `(w, x, y, z)`; normalized on use. Default identity.
    pub quaternion: [f64; 4],
    /// World velocity (m/s). Default zero.
    pub velocity: [f64; 3],
    /// Body rates (rad/s). Default zero.
    pub omega: [f64; 3],
    /// Motor speeds (rad/s); `None` = hover speed `sqrt(m g / (4 c_l))`. Default `None`.
    pub motor_speeds: Option<[f64; 4]>,
}

impl Default for InitialState {
    fn default() -> Self {
        Self {
            position: [0.0; 3],
            quaternion: [1.0, 0.0, 0.0, 0.0],
            velocity: [0.0; 3],
            omega: [0.0; 3],
            motor_speeds: None,
        }
    }
}

impl InitialState {
    /// Rejects a non-finite value, a zero quaternion or motor speeds outside the motor range
    /// of `params`, naming the field (`initial.quaternion`, `initial.motor_speeds[2]`, ...).
    pub fn validate(&self, params: &QuadParams) -> Result<()> {
        check_finite_slice("initial.position", &self.position)?;
        check_finite_slice("initial.quaternion", &self.quaternion)?;
        let qn: f64 = self.quaternion.iter().map(|x| x * x).sum::<f64>().sqrt();
        if qn < 1e-9 {
            return Err(invalid("initial.quaternion", "must not be zero"));
        }
        check_finite_slice("initial.velocity", &self.velocity)?;
        check_finite_slice("initial.omega", &self.omega)?;
        if let Some(m) = self.motor_speeds {
            for (i, w) in m.iter().enumerate() {
                let f = format!("initial.motor_speeds[{i}]");
                check_finite(&f, *w)?;
                if *w < params.motor_omega_min || *w > params.motor_omega_max {
                    return Err(invalid(
                        f,
                        format!(
                            "must be in [{}, {}], got {w}",
                            params.motor_omega_min, params.motor_omega_max
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The state this describes for the vehicle `params` (quaternion normalized, hover motor
    /// speed if `motor_speeds` is unset).
    pub fn to_state(&self, params: &QuadParams) -> QuadState {
        let mut q = Quaternion::new(
            self.quaternion[0],
            self.quaternion[1],
            self.quaternion[2],
            self.quaternion[3],
        );
        normalize(&mut q);
        let motors = self
            .motor_speeds
            .map(Vector4::from)
            .unwrap_or_else(|| Vector4::repeat(params.hover_motor_speed()));
        QuadState {
            pos_world: Vector3::from(self.position),
            q_world_body: q,
            vel_world: Vector3::from(self.velocity),
            omega_body: Vector3::from(self.omega),
            motor_speeds: motors,
        }
    }
}

/// The `[initial]` table of a setup file; every other key belongs to [`QuadParams`].
#[derive(Deserialize)]
struct InitialTable {
    #[serde(default)]
    initial: InitialState,
}

/// What a replay starts from: the vehicle and its initial state, read from one TOML file
/// (the [`QuadParams`] fields, plus an optional `[initial]` table).
///
/// ```
/// use ucnc_quadsim::replay::ReplaySetup;
/// let s = ReplaySetup::from_toml_str("mass = 1.0\n[initial]\nposition = [0.0, 0.0, 2.0]\n")
///     .unwrap();
/// assert_eq!(s.params.mass, 1.0);
/// assert_eq!(s.initial_state().pos_world.z, 2.0);
/// let e = ReplaySetup::from_toml_str("[initial]\nquaternion = [0.0, 0.0, 0.0, 0.0]\n");
/// assert!(e.unwrap_err().to_string().contains("initial.quaternion"));
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReplaySetup {
    /// The vehicle. Default: the paper's platform.
    pub params: QuadParams,
    /// The initial state. Default: at rest at the origin, hover motor speed.
    pub initial: InitialState,
}

impl ReplaySetup {
    /// Parses and validates a setup.
    pub fn from_toml_str(s: &str) -> Result<Self> {
        Self::parse(s, None)
    }

    /// Reads and validates a setup file.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let s = crate::error::read_file(path)?;
        Self::parse(&s, Some(path))
    }

    fn parse(s: &str, path: Option<&Path>) -> Result<Self> {
        let params: QuadParams = crate::error::from_toml(s, path.map(Path::to_path_buf))?;
        params.validate()?;
        let t: InitialTable = crate::error::from_toml(s, path.map(Path::to_path_buf))?;
        t.initial.validate(&params)?;
        Ok(Self {
            params,
            initial: t.initial,
        })
    }

    /// The initial state ([`InitialState::to_state`]).
    pub fn initial_state(&self) -> QuadState {
        self.initial.to_state(&self.params)
    }
}

/// What the command columns mean.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ReplayMode {
    /// `t,omega1,omega2,omega3,omega4` motor speed commands (rad/s).
    #[default]
    Motors,
    /// `t,thrust,wx,wy,wz` collective thrust (m/s^2) and body rates (rad/s).
    Ctbr,
}

impl ReplayMode {
    /// Expected CSV header.
    pub fn header(self) -> [&'static str; 5] {
        match self {
            Self::Motors => ["t", "omega1", "omega2", "omega3", "omega4"],
            Self::Ctbr => ["t", "thrust", "wx", "wy", "wz"],
        }
    }
}

/// Most RK4 steps one replay may take (all intervals together): about 10 s of CPU time. A
/// time gap of 1e7 s at `dt = 1e-3` would need 1e10 steps (hours); the replay refuses it
/// before integrating, naming the row.
pub const MAX_REPLAY_STEPS: u64 = 50_000_000;

/// One command row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommandRow {
    /// 1-based line of the row in the input (the header is line 1); 0 if not from a file.
    pub line: u64,
    /// Time (s).
    pub t: f64,
    /// Four command values (meaning by [`ReplayMode`]).
    pub cmd: [f64; 4],
}

/// Output CSV header.
pub const STATE_HEADER: [&str; 18] = [
    "t", "px", "py", "pz", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "wx", "wy", "wz", "o1", "o2",
    "o3", "o4",
];

fn csv_err(line: u64, message: impl Into<String>) -> QuadsimError {
    QuadsimError::Csv {
        line,
        message: message.into(),
    }
}

/// Parses and checks a command CSV. Errors name the 1-based line (header = line 1).
pub fn parse_commands<R: Read>(reader: R, mode: ReplayMode) -> Result<Vec<CommandRow>> {
    let mut rdr = csv::ReaderBuilder::new()
        .has_headers(true)
        .trim(csv::Trim::All)
        .flexible(true)
        .from_reader(reader);
    let header = rdr
        .headers()
        .map_err(|e| csv_err(e.position().map_or(1, |p| p.line()), e.to_string()))?
        .clone();
    let want = mode.header();
    if header.len() != 5 || header.iter().zip(want).any(|(h, w)| h != w) {
        return Err(csv_err(
            1,
            format!(
                "header must be `{}`, got `{}`",
                want.join(","),
                header.iter().collect::<Vec<_>>().join(",")
            ),
        ));
    }
    let mut rows: Vec<CommandRow> = Vec::new();
    for rec in rdr.records() {
        let rec = rec.map_err(|e| csv_err(e.position().map_or(0, |p| p.line()), e.to_string()))?;
        let line = rec.position().map_or(0, |p| p.line());
        if rec.len() != 5 {
            return Err(csv_err(
                line,
                format!("expected 5 columns, got {}", rec.len()),
            ));
        }
        let mut v = [0.0; 5];
        for (i, f) in rec.iter().enumerate() {
            let x: f64 = f.parse().map_err(|_| {
                csv_err(line, format!("column `{}`: `{f}` is not a number", want[i]))
            })?;
            if !x.is_finite() {
                return Err(csv_err(
                    line,
                    format!("column `{}`: value must be finite, got {f}", want[i]),
                ));
            }
            v[i] = x;
        }
        if let Some(prev) = rows.last() {
            if v[0] <= prev.t {
                return Err(csv_err(
                    line,
                    format!("time {} is not after the previous row's {}", v[0], prev.t),
                ));
            }
        }
        let neg = match mode {
            ReplayMode::Motors => (1..5).find(|&i| v[i] < 0.0),
            ReplayMode::Ctbr => (v[1] < 0.0).then_some(1),
        };
        if let Some(i) = neg {
            return Err(csv_err(
                line,
                format!("column `{}` must be >= 0, got {}", want[i], v[i]),
            ));
        }
        rows.push(CommandRow {
            line,
            t: v[0],
            cmd: [v[1], v[2], v[3], v[4]],
        });
    }
    if rows.is_empty() {
        return Err(csv_err(1, "no command rows"));
    }
    Ok(rows)
}

/// Integrates `rows` from `init` (module docs); returns `(t_k, state at t_k)` for every row.
///
/// Errors, before integrating anything, if `dt` is outside
/// `[MIN_PHYSICS_DT, QuadParams::max_stable_dt()]` (an unstable or endless integration) or the
/// rows need more than [`MAX_REPLAY_STEPS`] steps in total (naming the row where the budget
/// runs out); and, while integrating, as soon as the state stops being finite (naming the row),
/// so a non-finite state is never returned.
pub fn replay(
    quad: &Quadrotor,
    init: QuadState,
    rows: &[CommandRow],
    mode: ReplayMode,
    dt: f64,
) -> Result<Vec<(f64, QuadState)>> {
    quad.params().check_dt("dt", dt)?;
    let steps_of = |k: usize| -> f64 {
        let span = rows[k + 1].t - rows[k].t;
        ((span / dt) - 1e-9).ceil().max(1.0)
    };
    let mut total = 0.0f64;
    for k in 0..rows.len().saturating_sub(1) {
        total += steps_of(k);
        if total > MAX_REPLAY_STEPS as f64 {
            return Err(csv_err(
                rows[k + 1].line,
                format!(
                    "replaying up to t = {} s at dt = {dt} s needs more than {MAX_REPLAY_STEPS} \
                     RK4 steps (the gap from t = {} s alone needs {:.3e}); shorten the gaps or \
                     use a larger --dt",
                    rows[k + 1].t,
                    rows[k].t,
                    steps_of(k)
                ),
            ));
        }
    }
    if !init.is_finite() {
        return Err(crate::error::invalid(
            "initial",
            "initial state is not finite",
        ));
    }
    let mut out = Vec::with_capacity(rows.len());
    let mut s = init;
    for (k, row) in rows.iter().enumerate() {
        out.push((row.t, s));
        let Some(next) = rows.get(k + 1) else { break };
        let n = steps_of(k) as usize;
        let h = (next.t - row.t) / n as f64;
        let c = row.cmd;
        for _ in 0..n {
            match mode {
                ReplayMode::Motors => quad.step(&mut s, &Vector4::from(c), h),
                ReplayMode::Ctbr => {
                    quad.step_ctbr(&mut s, c[0], &Vector3::new(c[1], c[2], c[3]), h);
                }
            }
        }
        if !s.is_finite() {
            return Err(csv_err(
                next.line,
                format!(
                    "the state became non-finite at t = {} s holding the command of line {}; \
                     nothing is written",
                    next.t, row.line
                ),
            ));
        }
    }
    Ok(out)
}

/// Writes states as CSV with [`STATE_HEADER`].
pub fn write_states<W: Write>(writer: W, states: &[(f64, QuadState)]) -> Result<()> {
    let mut w = csv::Writer::from_writer(writer);
    let io = |e: csv::Error| QuadsimError::Write {
        message: e.to_string(),
    };
    w.write_record(STATE_HEADER).map_err(io)?;
    for (t, s) in states {
        let q = &s.q_world_body;
        let vals = [
            *t,
            s.pos_world.x,
            s.pos_world.y,
            s.pos_world.z,
            q.w,
            q.i,
            q.j,
            q.k,
            s.vel_world.x,
            s.vel_world.y,
            s.vel_world.z,
            s.omega_body.x,
            s.omega_body.y,
            s.omega_body.z,
            s.motor_speeds[0],
            s.motor_speeds[1],
            s.motor_speeds[2],
            s.motor_speeds[3],
        ];
        w.write_record(vals.iter().map(|v| v.to_string()))
            .map_err(io)?;
    }
    w.flush()
        .map_err(|e| csv_err(0, format!("write failed: {e}")))?;
    Ok(())
}
