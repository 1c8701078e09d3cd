//! The observation of the racing task: its options ([`ObservationConfig`], the
//! `[observation]` section of an env config) and the one description of where each of its
//! blocks sits ([`ObservationLayout`]).
//!
//! The layout is derived from the options alone and is what every reader of an observation
//! uses: [`ObservationConfig::dim`] is its length, the writer
//! (`RaceEnv::write_observation`) fills exactly its blocks in its order (checked by the tests
//! for every option combination), and a tool that reads or rewrites single blocks looks them
//! up by name ([`ObservationLayout::block`]) instead of counting floats. It is serde
//! serializable, so it can be stored next to a policy and compared with an env's
//! ([`ObservationLayout::difference`] names the first block that differs).
//!
//! ```
//! use ucnc_quadsim::observation::{BlockFrame, ObsBlock, ObservationConfig};
//! let layout = ObservationConfig::default().layout();
//! assert_eq!(layout.dim(), 46);
//! let gate = layout.block(ObsBlock::NEXT_GATE).unwrap();
//! assert_eq!((gate.offset, gate.size, gate.frame), (18, 12, BlockFrame::World));
//! assert_eq!(layout.range(ObsBlock::PREVIOUS_ACTION), Some(42..46));
//! assert!(layout.block(ObsBlock::HISTORY).is_none());
//! println!("{layout}"); // one line per block: range, name, size, frame, content
//! let paper = ObservationConfig::paper().layout();
//! let why = layout.difference(&paper).unwrap();
//! assert!(why.contains("body_rates"), "{why}");
//! ```

use serde::{Deserialize, Serialize};
use std::fmt;
use std::ops::Range;

/// How the next gate is encoded in the observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GateEncoding {
    /// Gate center relative to the drone (3), paper.
    Center,
    /// The four inner corners relative to the drone (12), UZH racing code.
    #[default]
    Corners,
}

/// Frame of the gate vectors in the observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ObsFrame {
    /// World frame.
    #[default]
    World,
    /// Body frame (rotated by `R^T`).
    Body,
}

/// An optional observation block.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Toggle {
    /// Left out.
    Off,
    /// Included.
    #[default]
    On,
}

/// Observation options. The layout (in order, `f32`; [`ObservationLayout`] gives it for a
/// config, block by block) is:
///
/// | block | len | content |
/// |---|---|---|
/// | position | 3 | `p` world (m) |
/// | velocity | 3 | `v` body frame (m/s) |
/// | attitude | 9 | `R_world_body` row-major |
/// | body rates (`body_rates = on`) | 3 | `omega` (rad/s) |
/// | next gate | 3 / 12 | `Center`: `c - p`; `Corners`: `corner_k - p`, k = 0..3 ([`crate::Gate::corners`] order), in `frame` |
/// | gate after next (`next_next = on`) | 3 / 12 | `Center`: `c' - c`; `Corners`: `corner'_k - corner_k`, in `frame` |
/// | previous action (`previous_action = on`) | 4 | last action, clipped to `[-1, 1]` |
/// | airframe (`airframe = on`) | 9 | this episode's airframe figures ([`crate::figures`]) |
/// | latency (`latency = on`) | 1 | the command latency the flight stack knows (s) |
///
/// `obs_dim`: paper (`Center`, all off) 18; default (`Corners`, all on) 46; `Center` with all on 28;
/// `Corners` with all off 27. The conditioning is *not* in the observation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationConfig {
    /// Next-gate encoding. Default `Corners`.
    pub gate: GateEncoding,
    /// Frame of the gate vectors. Default `World`.
    pub frame: ObsFrame,
    /// Include the gate after next. Default `On`.
    pub next_next: Toggle,
    /// Include the body rates. Default `On`.
    pub body_rates: Toggle,
    /// Include the previous action. Default `On`.
    pub previous_action: Toggle,
    /// Include the airframe figures of the episode's described airframe
    /// ([`crate::figures`]): the airframe as an input of the policy, for a policy trained
    /// over a distribution of described airframes (`randomization.described = true`,
    /// [`crate::Randomization`]). Default `Off`.
    pub airframe: Toggle,
    /// Include the command latency the flight stack knows (s, one float): the configured
    /// `action_latency_steps` times `physics_dt`, plus this episode's drawn extra with
    /// described randomization (`randomization.described = true`). A latency measured on the
    /// robot and written into the config is then told to the policy, as a described airframe
    /// is. Default `Off`.
    pub latency: Toggle,
    /// Steps of history appended last, newest first: for each of the `history` policy steps
    /// before this one, the body velocity (3, m/s) and body rates (3, rad/s) observed then
    /// (noise included) and the action chosen then (4), 10 floats per step. Lets a policy see
    /// how the robot answered its last commands (latency, drag, thrust). At an episode's start
    /// every entry holds the first observation's values and a zero action. Default 0, at most
    /// 50.
    pub history: usize,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self {
            gate: GateEncoding::Corners,
            frame: ObsFrame::World,
            next_next: Toggle::On,
            body_rates: Toggle::On,
            previous_action: Toggle::On,
            airframe: Toggle::Off,
            latency: Toggle::Off,
            history: 0,
        }
    }
}

impl ObservationConfig {
    /// The paper's observation: position, body velocity, rotation matrix, next gate center (18).
    pub fn paper() -> Self {
        Self {
            gate: GateEncoding::Center,
            frame: ObsFrame::World,
            next_next: Toggle::Off,
            body_rates: Toggle::Off,
            previous_action: Toggle::Off,
            airframe: Toggle::Off,
            latency: Toggle::Off,
            history: 0,
        }
    }

    /// Length of the observation vector (see the type docs): [`ObservationLayout::dim`] of
    /// [`Self::layout`].
    pub fn dim(&self) -> usize {
        self.layout().dim()
    }

    /// Where each block of the observation sits ([`ObservationLayout`]).
    pub fn layout(&self) -> ObservationLayout {
        ObservationLayout::new(self)
    }
}

/// Floats per step of [`ObservationConfig::history`]: body velocity, body rates, action.
pub const HISTORY_ENTRY: usize = 10;
/// Largest [`ObservationConfig::history`].
pub const MAX_HISTORY: usize = 50;

/// The frame (or kind) of the values in an observation block.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BlockFrame {
    /// Vectors in the world frame (z up).
    World,
    /// Vectors in the body frame (x forward, z along the thrust).
    Body,
    /// The rotation matrix `R_world_body` (body to world), row-major.
    WorldFromBody,
    /// No frame: normalized actions in `[-1, 1]`, or airframe figures.
    None,
}

impl BlockFrame {
    /// The serialized name (`world`, `body`, `world_from_body`, `none`).
    pub fn name(self) -> &'static str {
        match self {
            Self::World => "world",
            Self::Body => "body",
            Self::WorldFromBody => "world_from_body",
            Self::None => "none",
        }
    }
}

impl From<ObsFrame> for BlockFrame {
    fn from(f: ObsFrame) -> Self {
        match f {
            ObsFrame::World => Self::World,
            ObsFrame::Body => Self::Body,
        }
    }
}

/// One block of an observation: `size` floats from `offset`, named (the names are the
/// associated constants, e.g. [`ObsBlock::NEXT_GATE`]).
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsBlock {
    /// The block's name, one of the associated constants.
    pub name: String,
    /// Index of its first float in the observation.
    pub offset: usize,
    /// Number of floats.
    pub size: usize,
    /// Frame of its vectors.
    pub frame: BlockFrame,
}

impl ObsBlock {
    /// `p`, the position, world frame (m). 3 floats.
    pub const POSITION: &'static str = "position";
    /// `v_B`, the velocity in the body frame (m/s). 3 floats.
    pub const VELOCITY: &'static str = "velocity";
    /// `R_world_body`, row-major. 9 floats.
    pub const ATTITUDE: &'static str = "attitude";
    /// `omega`, the body rates (rad/s), with `body_rates = on`. 3 floats.
    pub const BODY_RATES: &'static str = "body_rates";
    /// The next gate relative to the drone (m), in the configured frame: its center minus
    /// the position (3 floats, `gate = center`) or its four inner corners minus the position
    /// (12, `gate = corners`, [`crate::Gate::corners`] order).
    pub const NEXT_GATE: &'static str = "next_gate";
    /// The gate after next relative to the next gate (m), same encoding and frame, with
    /// `next_next = on`.
    pub const NEXT_NEXT_GATE: &'static str = "next_next_gate";
    /// The previous action, clipped to `[-1, 1]`, with `previous_action = on`. 4 floats.
    pub const PREVIOUS_ACTION: &'static str = "previous_action";
    /// The episode's airframe figures ([`crate::figures`]), with `airframe = on`.
    /// [`crate::AIRFRAME_FIGURES`] floats.
    pub const AIRFRAME: &'static str = "airframe";
    /// The command latency the flight stack knows (s), with `latency = on`. 1 float.
    pub const LATENCY: &'static str = "latency";
    /// [`ObservationConfig::history`] entries of [`HISTORY_ENTRY`] floats, newest first:
    /// body velocity (m/s), body rates (rad/s) and the action chosen then.
    pub const HISTORY: &'static str = "history";

    /// The floats of this block in the observation.
    pub fn range(&self) -> Range<usize> {
        self.offset..self.offset + self.size
    }

    /// What the block holds and in which unit, for people ([`ObservationLayout::describe`]).
    pub fn content(&self) -> String {
        let gate = |what: &str| match self.size {
            3 => format!("{what} center (m)"),
            12 => format!("{what} 4 inner corners (m)"),
            n => format!("{what} ({n} floats, m)"),
        };
        match self.name.as_str() {
            Self::POSITION => "position (m)".into(),
            Self::VELOCITY => "velocity (m/s)".into(),
            Self::ATTITUDE => "rotation matrix R_world_body, row-major".into(),
            Self::BODY_RATES => "body rates (rad/s)".into(),
            Self::NEXT_GATE => gate("next gate minus position:"),
            Self::NEXT_NEXT_GATE => gate("gate after next minus next gate:"),
            Self::PREVIOUS_ACTION => "previous action, in [-1, 1]".into(),
            Self::LATENCY => "command latency known to the flight stack (s)".into(),
            Self::AIRFRAME => {
                "airframe figures: ln(c_max/g), ln(J/m) x3, ln(k_mot), kappa/0.01, drag x3".into()
            }
            Self::HISTORY => format!(
                "{} earlier steps, newest first: velocity (m/s), body rates (rad/s), action",
                self.size / HISTORY_ENTRY
            ),
            other => format!("{other} (unknown block)"),
        }
    }
}

/// Where each block of an observation sits: the blocks in order, contiguous from 0 (see
/// the module docs). Built from the options by [`ObservationLayout::new`] (or
/// [`ObservationConfig::layout`]); serde-serializable (`{ blocks = [{ name, offset, size,
/// frame }, ...] }`), and a deserialized one is checked to be contiguous with unique names.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "LayoutRepr", into = "LayoutRepr")]
pub struct ObservationLayout {
    blocks: Vec<ObsBlock>,
}

/// The serialized form of an [`ObservationLayout`] (checked on the way in).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LayoutRepr {
    blocks: Vec<ObsBlock>,
}

impl TryFrom<LayoutRepr> for ObservationLayout {
    type Error = String;
    fn try_from(r: LayoutRepr) -> Result<Self, String> {
        let mut at = 0;
        for (i, b) in r.blocks.iter().enumerate() {
            if b.offset != at {
                return Err(format!(
                    "observation layout: block `{}` starts at {}, expected {at} (blocks must be \
                     contiguous from 0)",
                    b.name, b.offset
                ));
            }
            if r.blocks[..i].iter().any(|c| c.name == b.name) {
                return Err(format!("observation layout: block `{}` twice", b.name));
            }
            at += b.size;
        }
        Ok(Self { blocks: r.blocks })
    }
}

impl From<ObservationLayout> for LayoutRepr {
    fn from(l: ObservationLayout) -> Self {
        Self { blocks: l.blocks }
    }
}

impl ObservationLayout {
    /// The layout of the observation `o` configures, in the order the writer fills it:
    /// position, velocity, attitude, body rates, next gate, gate after next, previous action,
    /// airframe figures, latency, history (the optional ones only where switched on).
    pub fn new(o: &ObservationConfig) -> Self {
        let gate = match o.gate {
            GateEncoding::Center => 3,
            GateEncoding::Corners => 12,
        };
        let gate_frame = BlockFrame::from(o.frame);
        let on = |t: Toggle| t == Toggle::On;
        let wanted = [
            (ObsBlock::POSITION, 3, BlockFrame::World, true),
            (ObsBlock::VELOCITY, 3, BlockFrame::Body, true),
            (ObsBlock::ATTITUDE, 9, BlockFrame::WorldFromBody, true),
            (ObsBlock::BODY_RATES, 3, BlockFrame::Body, on(o.body_rates)),
            (ObsBlock::NEXT_GATE, gate, gate_frame, true),
            (ObsBlock::NEXT_NEXT_GATE, gate, gate_frame, on(o.next_next)),
            (
                ObsBlock::PREVIOUS_ACTION,
                4,
                BlockFrame::None,
                on(o.previous_action),
            ),
            (
                ObsBlock::AIRFRAME,
                crate::figures::AIRFRAME_FIGURES,
                BlockFrame::None,
                on(o.airframe),
            ),
            (ObsBlock::LATENCY, 1, BlockFrame::None, on(o.latency)),
            (
                ObsBlock::HISTORY,
                HISTORY_ENTRY * o.history,
                BlockFrame::Body,
                o.history > 0,
            ),
        ];
        let mut blocks = Vec::with_capacity(wanted.len());
        let mut offset = 0;
        for (name, size, frame, present) in wanted {
            if present {
                blocks.push(ObsBlock {
                    name: name.to_string(),
                    offset,
                    size,
                    frame,
                });
                offset += size;
            }
        }
        Self { blocks }
    }

    /// The blocks, in order.
    pub fn blocks(&self) -> &[ObsBlock] {
        &self.blocks
    }

    /// Length of the observation (the end of the last block).
    pub fn dim(&self) -> usize {
        self.blocks.last().map_or(0, |b| b.offset + b.size)
    }

    /// The block named `name` (an [`ObsBlock`] constant), if this observation has it.
    pub fn block(&self, name: &str) -> Option<&ObsBlock> {
        self.blocks.iter().find(|b| b.name == name)
    }

    /// The floats of the block named `name`, if this observation has it.
    pub fn range(&self, name: &str) -> Option<Range<usize>> {
        self.block(name).map(ObsBlock::range)
    }

    /// The first difference from `other`, naming the block (`None` when equal): a block one
    /// has and the other lacks, or one at another offset, of another size or frame.
    pub fn difference(&self, other: &Self) -> Option<String> {
        let show = |b: &ObsBlock| {
            format!(
                "{} floats at {} ({} frame)",
                b.size,
                b.offset,
                b.frame.name()
            )
        };
        for b in &self.blocks {
            match other.block(&b.name) {
                None => {
                    return Some(format!(
                        "block `{}` is missing from the other layout",
                        b.name
                    ))
                }
                Some(o) if o != b => {
                    return Some(format!(
                        "block `{}`: {} here, {} in the other layout",
                        b.name,
                        show(b),
                        show(o)
                    ))
                }
                Some(_) => {}
            }
        }
        other
            .blocks
            .iter()
            .find(|o| self.block(&o.name).is_none())
            .map(|o| format!("block `{}` is only in the other layout", o.name))
    }

    /// A table for people: one line per block with its floats, name, size, frame and content
    /// (the same text as `Display`).
    pub fn describe(&self) -> String {
        self.to_string()
    }
}

impl fmt::Display for ObservationLayout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "observation layout, {} floats:", self.dim())?;
        for b in &self.blocks {
            let r = b.range();
            writeln!(
                f,
                "  {:>9}  {:<15} {:>3}  {:<15}  {}",
                format!("{}..{}", r.start, r.end),
                b.name,
                b.size,
                b.frame.name(),
                b.content()
            )?;
        }
        Ok(())
    }
}
