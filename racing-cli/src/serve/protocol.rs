//! What the live-flight server and its page say to each other: JSON text messages over one
//! WebSocket per viewer (`/ws`), tagged by a `type` field, SI units.
//!
//! Server to viewer ([`ServerMsg`]):
//! - `hello` once on connect: the policy, the track, the knobs and their current values, the
//!   simulator's rates;
//! - `frame` after every policy step (50 Hz), sent when the step's sim time comes due on the
//!   wall clock: `{"type":"frame","flight":1,"t":3.14,"pos":[x,y,z],"vel":[..],"speed":..,`
//!   `"yaw_deg":..,"thrust":..,"thrust_requested":..,"knob":[4.5],"next_gate":2,`
//!   `"lap_times":[5.3],"rtf":1.0,"load":0.02}`;
//! - `ended` when a flight ends (crash or time limit); the next flight starts from the track's
//!   start pose shortly after, with `flight` one higher;
//! - `error` in answer to a message the server could not use.
//!
//! Viewer to server ([`ClientMsg`]): `{"type":"set_knob","name":"twr","value":2.7}`. The
//! simulator reads the knob before each step, so a value received during step `k` acts from
//! step `k + 1` on: within one control step (20 ms).
//!
//! `GET /api/state` answers a [`Status`]: the latest frame (its `knob` is the conditioning the
//! simulator flew that step with), the knob values asked for, and counters.

use quadsim::Track;
use serde::{Deserialize, Serialize};

use super::knobs::Knob;

/// Longest viewer message accepted (bytes); a `set_knob` is about 50.
pub const MAX_CLIENT_MSG_BYTES: usize = 1024;

/// A message from the server to a viewer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMsg {
    /// Sent once on connect.
    Hello(Hello),
    /// One policy step.
    Frame(Frame),
    /// A flight ended.
    Ended(Ended),
    /// A viewer's message was refused.
    Error {
        /// Why, for a person.
        message: String,
    },
}

/// What a viewer needs to draw: sent once on connect.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// The policy's label (its run folder or file name).
    pub policy: String,
    /// Its architecture, e.g. `film*-c`.
    pub architecture: String,
    /// Whether the network reads the knobs (a `fixed` policy does not; the simulator still
    /// clamps the thrust to the TWR knob).
    pub sees_conditioning: bool,
    /// The track: gates (center m, heading deg, opening m), start pose, world box (m).
    pub track: Track,
    /// The knobs, in conditioning-vector order.
    pub knobs: Vec<Knob>,
    /// The knob values in force now, one per knob.
    pub knob: Vec<f32>,
    /// Policy (control) rate (Hz).
    pub policy_rate_hz: f64,
    /// Physics step (s).
    pub physics_dt: f64,
    /// Gravity (m/s^2), to show thrust as a multiple of g.
    pub gravity: f64,
    /// Maximum mass-normalized thrust `c_max` of the platform (m/s^2).
    pub c_max: f64,
}

/// One policy step of the live flight.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Flight number, from 1; a new flight starts after each crash or time limit.
    pub flight: u64,
    /// Flight time at the end of the step (s).
    pub t: f64,
    /// Position, world (m).
    pub pos: [f64; 3],
    /// Velocity, world (m/s).
    pub vel: [f64; 3],
    /// Speed `|vel|` (m/s).
    pub speed: f64,
    /// Heading of the body x axis about world +z (deg, 0 = world +x, counter-clockwise).
    pub yaw_deg: f64,
    /// Mass-normalized thrust applied in the step, after the TWR clamp (m/s^2).
    pub thrust: f64,
    /// Thrust the policy asked for, before the clamp (m/s^2).
    pub thrust_requested: f64,
    /// The conditioning vector the simulator flew this step with (knob units).
    pub knob: Vec<f32>,
    /// Index (0-based) of the gate to pass next.
    pub next_gate: usize,
    /// Lap times completed in this flight (s), gate 1 to gate 1.
    pub lap_times: Vec<f64>,
    /// Real-time factor of this flight so far: sim time / wall time (-).
    pub rtf: f64,
    /// Share of the step period spent computing policy and physics, mean over the flight (-).
    pub load: f64,
}

/// The end of a flight.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ended {
    /// Flight number.
    pub flight: u64,
    /// Flight time (s).
    pub t: f64,
    /// Why, e.g. `crashed: Floor` or `time limit`.
    pub reason: String,
    /// Lap times flown (s).
    pub lap_times: Vec<f64>,
}

/// A message from a viewer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClientMsg {
    /// Turn knob `name` to `value` (knob units; clamped to the trained range).
    SetKnob {
        /// `twr` or `view_offset_deg`.
        name: String,
        /// The value.
        value: f64,
    },
}

/// Why a viewer's message was refused.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    /// Longer than [`MAX_CLIENT_MSG_BYTES`].
    #[error("message of {len} bytes is longer than the {max} accepted")]
    TooLong {
        /// Its length (bytes).
        len: usize,
        /// The limit (bytes).
        max: usize,
    },
    /// Not JSON, or not a known message.
    #[error("not a message this server knows ({0}); expected e.g. {{\"type\":\"set_knob\",\"name\":\"twr\",\"value\":2.7}}")]
    Malformed(#[from] serde_json::Error),
}

impl ClientMsg {
    /// Parses one text message from a viewer.
    pub fn parse(text: &str) -> Result<Self, ProtocolError> {
        if text.len() > MAX_CLIENT_MSG_BYTES {
            return Err(ProtocolError::TooLong {
                len: text.len(),
                max: MAX_CLIENT_MSG_BYTES,
            });
        }
        Ok(serde_json::from_str(text)?)
    }
}

impl ServerMsg {
    /// The message as JSON text.
    pub fn encode(&self) -> String {
        // Invariant: these types hold only strings, numbers, bools and sequences (no map with
        // non-string keys, no custom serializer), for which serde_json cannot fail; a
        // non-finite float is written as `null`.
        serde_json::to_string(self).expect("server messages always serialize")
    }
}

/// The answer of `GET /api/state`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// The latest step, if the first has been flown.
    pub frame: Option<Frame>,
    /// The knob values asked for by the viewers (the simulator takes them at its next step).
    pub knob_requested: Vec<f32>,
    /// Viewers connected now.
    pub viewers: usize,
    /// Policy steps flown since the server started.
    pub steps: u64,
    /// Steps that fell more than the allowed lag behind the wall clock (pacing module).
    pub slips: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> Frame {
        Frame {
            flight: 2,
            t: 0.5,
            pos: [1.0, -2.0, 3.0],
            vel: [4.0, 0.0, -3.0],
            speed: 5.0,
            yaw_deg: 90.0,
            thrust: 19.62,
            thrust_requested: 30.0,
            knob: vec![2.0],
            next_gate: 3,
            lap_times: vec![5.25],
            rtf: 1.0,
            load: 0.01,
        }
    }

    #[test]
    fn frames_are_tagged_json_that_round_trips() {
        let m = ServerMsg::Frame(frame());
        let text = m.encode();
        assert!(text.starts_with(r#"{"type":"frame","flight":2,"t":0.5,"pos":[1.0,-2.0,3.0]"#));
        assert!(text.contains(r#""knob":[2.0]"#), "{text}");
        let back: ServerMsg = serde_json::from_str(&text).unwrap();
        assert_eq!(back, m);
        let e = ServerMsg::Error {
            message: "no".into(),
        };
        assert_eq!(e.encode(), r#"{"type":"error","message":"no"}"#);
    }

    #[test]
    fn non_finite_numbers_become_null_not_a_failure() {
        let mut f = frame();
        f.speed = f64::NAN;
        assert!(ServerMsg::Frame(f).encode().contains(r#""speed":null"#));
    }

    #[test]
    fn set_knob_parses() {
        let m = ClientMsg::parse(r#"{"type":"set_knob","name":"twr","value":2.7}"#).unwrap();
        assert_eq!(
            m,
            ClientMsg::SetKnob {
                name: "twr".into(),
                value: 2.7
            }
        );
    }

    #[test]
    fn bad_viewer_messages_are_errors_with_a_hint() {
        for bad in [
            "",
            "twr=2",
            r#"{"type":"reset"}"#,
            r#"{"type":"set_knob","name":"twr"}"#,
            r#"{"type":"set_knob","name":"twr","value":"fast"}"#,
            r#"{"type":"set_knob","name":"twr","value":2,"extra":1}"#,
        ] {
            let e = ClientMsg::parse(bad).unwrap_err();
            assert!(e.to_string().contains("set_knob"), "{bad:?}: {e}");
        }
        let long = format!(
            r#"{{"type":"set_knob","name":"{}","value":1}}"#,
            "x".repeat(2000)
        );
        assert!(matches!(
            ClientMsg::parse(&long),
            Err(ProtocolError::TooLong { max: 1024, .. })
        ));
    }
}
