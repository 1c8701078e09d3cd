//! User conditioning `zeta`: maximum thrust-to-weight ratio and/or viewing yaw offset
//! (paper Sec. III-B.2, docs/DESIGN.md section 5).
//!
//! Vector layout (raw physical units, `cond_dim` floats per environment):
//!
//! | [`ConditioningKind`] | `cond_dim` | vector |
//! |---|---|---|
//! | `None` | 0 | `[]` |
//! | `Twr` | 1 | `[twr]` (-, thrust-to-weight ratio) |
//! | `View` | 1 | `[view_offset_deg]` (deg) |
//! | `TwrView` | 2 | `[twr, view_offset_deg]` |
//!
//! A kind without TWR means no thrust limit (the TWR is the platform's physical maximum);
//! a kind without view means offset 0.
//!
//! # The viewing direction and the heading error
//! Let `g = (c - p) / |c - p|` be the unit vector from the drone's position `p` to the center
//! `c` of the next gate (world frame) and `R_z(psi)` the rotation by the viewing offset `psi`
//! (`view_offset_deg`) about the world `+z` axis (positive turns the view to the left, seen
//! from above). The commanded viewing direction is `w = R_z(psi) g`: the offset turns the view
//! about the vertical and keeps the gate's elevation. With `a = R_world_body a_body` the camera's
//! optical axis (`EnvConfig::camera_axis_body`, body `+x` by default), the heading error is the
//! angle between the two,
//!
//! `delta_cam = angle(a, w) = atan2(|a x w|, a . w)`, in `[0, pi]` rad,
//!
//! the `delta_cam` of the perception reward `r_perc = lambda2 exp(lambda3 delta_cam^4)`
//! ([`crate::RewardConfig`]). It holds a yaw part (the drone faces elsewhere) and an elevation
//! part (the drone tilts its thrust axis to accelerate, and a body-fixed camera tilts with it):
//! a camera perpendicular to the thrust axis cannot be closer to `w` than
//! `asin(|w . z_body|)`, so accelerating toward the viewing direction costs heading error no
//! policy can avoid.

use crate::error::{check_finite, check_positive, check_probability, check_up_to, invalid, Result};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Which conditioning signal the task uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ConditioningKind {
    /// No conditioning (`cond_dim = 0`).
    None,
    /// Maximum thrust-to-weight ratio, `[twr]`.
    #[default]
    Twr,
    /// Viewing yaw offset, `[view_offset_deg]`.
    View,
    /// Both, `[twr, view_offset_deg]`.
    TwrView,
}

impl ConditioningKind {
    /// Length of the conditioning vector.
    pub fn dim(self) -> usize {
        match self {
            Self::None => 0,
            Self::Twr | Self::View => 1,
            Self::TwrView => 2,
        }
    }
}

/// How the conditioning of a new episode is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum ConditioningSampling {
    /// Uniform in the configured ranges, once per episode (training).
    #[default]
    Uniform,
    /// Always these values (fixed-TWR reference policies, evaluation).
    Fixed {
        /// Thrust-to-weight ratio (ignored by kinds without TWR).
        twr: f64,
        /// Viewing yaw offset (deg; ignored by kinds without view).
        view_offset_deg: f64,
    },
}

/// Conditioning configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConditioningConfig {
    /// Which signal. Default `Twr`.
    pub kind: ConditioningKind,
    /// TWR sampling range `[lo, hi]`. Default `[1.6, 4.5]` (paper Sec. IV-A).
    pub twr_range: [f64; 2],
    /// Viewing offset sampling range `[lo, hi]` (deg). Default `[-45, 45]`.
    pub view_range_deg: [f64; 2],
    /// Per-episode sampling or a fixed value. Default `Uniform`.
    pub sampling: ConditioningSampling,
    /// Probability (per component, per episode, `Uniform` sampling only) of drawing the value
    /// from the range's two edge bands instead of the whole range. Default 0 (plain uniform).
    ///
    /// With `p = edge_probability` and `w = edge_width`, the density over the normalised range
    /// `u in [0, 1]` is `(1 - p) + p / (2 w)` inside `[0, w]` and `[1 - w, 1]` and `1 - p`
    /// between: the ends, where a conditioned policy has the fewest neighbours to interpolate
    /// from, get more episodes. At 0 no extra random number is drawn, so runs are the same
    /// as before the option existed.
    pub edge_probability: f64,
    /// Width of each edge band as a fraction of the range, in `(0, 0.5]`. Default 0.1.
    pub edge_width: f64,
    /// The part of `twr_range` that `Uniform` draws come from, `[lo, hi]` inside `twr_range`.
    /// Default `None`: the whole range.
    ///
    /// The policy's encoding of the knob stays on `twr_range`, so a policy trained on a
    /// sub-range can be fine-tuned on the whole range (or the reverse) with the same network:
    /// a curriculum in stages.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub twr_sample_range: Option<[f64; 2]>,
    /// The part of `view_range_deg` that `Uniform` draws come from (deg), as
    /// [`ConditioningConfig::twr_sample_range`]. Default `None`: the whole range.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub view_sample_range_deg: Option<[f64; 2]>,
    /// Knob changes inside `Uniform` (training) episodes, so that a policy learns to recover
    /// from a turn of the knob it did not plan for, as a person turns it in flight. Default
    /// `None`: the knob holds for the whole episode, and no extra random number is drawn.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub changes: Option<KnobChanges>,
}

/// How the knob changes inside a training episode ([`ConditioningConfig::changes`]).
///
/// At every multiple of [`KnobChanges::every_s`] of episode time (a whole number of policy
/// steps) the knob changes with probability [`KnobChanges::probability`]: each component `x`
/// with a draw range `[lo, hi]` becomes `clamp(x + u (hi - lo) max_step, lo, hi)` with `u`
/// uniform in `[-1, 1]` (a walk), or, with [`KnobChanges::redraw`], a fresh draw as at an
/// episode start (edge bands included). With [`KnobChanges::focus`], a change that starts
/// with the TWR inside the focus's `from` interval jumps, with the focus's probability, to a
/// TWR drawn uniformly from its `to` interval instead (the other components walk as usual):
/// a transition the policy fails at is then trained far more often than a walk reaches it.
/// Evaluation and flights (`Fixed` sampling, or a knob set by the caller each step) never
/// change it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KnobChanges {
    /// Seconds of episode time between chances of a change. Default 2.
    pub every_s: f64,
    /// Probability of a change at each chance, in `[0, 1]`. Default 0.5.
    pub probability: f64,
    /// Largest step of a walk as a fraction of the draw range's width, in `(0, 1]`.
    /// Default 0.2 (0.58 of TWR on `[1.6, 4.5]`).
    pub max_step: f64,
    /// Draw a fresh value instead of walking. Default false.
    pub redraw: bool,
    /// A transition of the TWR trained more often than a walk reaches it. Default none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub focus: Option<FocusedChange>,
    /// Move to a changed knob as a ramp instead of at once: each component at most this
    /// fraction of its draw range's width per second (so `1 / 2.9` is 1 TWR/s on `[1.6, 4.5]`),
    /// as a slew-rate limit between a person and the flight stack passes a turn of the knob.
    /// A change due while a ramp runs retargets it. Default none (at once).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ramp_per_s: Option<f64>,
}

/// A jump of the TWR from one interval to another ([`KnobChanges::focus`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FocusedChange {
    /// TWR interval `[lo, hi]` a change must start in.
    pub from: [f64; 2],
    /// TWR interval `[lo, hi]` the jump lands in (uniformly), inside the draw range.
    pub to: [f64; 2],
    /// Probability, in `[0, 1]`, that a change starting in `from` jumps.
    pub probability: f64,
}

impl Default for KnobChanges {
    fn default() -> Self {
        Self {
            every_s: 2.0,
            probability: 0.5,
            max_step: 0.2,
            redraw: false,
            focus: None,
            ramp_per_s: None,
        }
    }
}

impl KnobChanges {
    /// Errors unless the interval is positive and finite and the probability and step lie in
    /// their ranges.
    pub fn validate(&self) -> Result<()> {
        check_positive("conditioning.changes.every_s", self.every_s)?;
        check_probability("conditioning.changes.probability", self.probability)?;
        check_up_to("conditioning.changes.max_step", self.max_step, 1.0)?;
        if let Some(r) = self.ramp_per_s {
            check_positive("conditioning.changes.ramp_per_s", r)?;
        }
        if let Some(f) = &self.focus {
            check_probability("conditioning.changes.focus.probability", f.probability)?;
            for (field, [lo, hi]) in [
                ("conditioning.changes.focus.from", f.from),
                ("conditioning.changes.focus.to", f.to),
            ] {
                if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                    return Err(invalid(
                        field,
                        format!("need finite lo <= hi, got [{lo}, {hi}]"),
                    ));
                }
            }
            if self.redraw {
                return Err(invalid(
                    "conditioning.changes.focus",
                    "a focus refines a walk; it has no meaning with `redraw`",
                ));
            }
        }
        Ok(())
    }

    /// Policy steps between chances at `policy_rate_hz` (at least 1).
    pub fn period_steps(&self, policy_rate_hz: f64) -> u32 {
        (self.every_s * policy_rate_hz).round().max(1.0) as u32
    }
}

impl Default for ConditioningConfig {
    fn default() -> Self {
        Self {
            kind: ConditioningKind::Twr,
            twr_range: [1.6, 4.5],
            view_range_deg: [-45.0, 45.0],
            sampling: ConditioningSampling::Uniform,
            edge_probability: 0.0,
            edge_width: 0.1,
            twr_sample_range: None,
            view_sample_range_deg: None,
            changes: None,
        }
    }
}

impl ConditioningConfig {
    /// Ranges finite and ordered, TWR positive, offsets within +-180 deg.
    pub fn validate(&self) -> Result<()> {
        let [lo, hi] = self.twr_range;
        check_finite("conditioning.twr_range[0]", lo)?;
        check_finite("conditioning.twr_range[1]", hi)?;
        if lo <= 0.0 || lo > hi {
            return Err(invalid(
                "conditioning.twr_range",
                format!("need 0 < lo <= hi, got [{lo}, {hi}]"),
            ));
        }
        let [lo, hi] = self.view_range_deg;
        check_finite("conditioning.view_range_deg[0]", lo)?;
        check_finite("conditioning.view_range_deg[1]", hi)?;
        if lo > hi || lo < -180.0 || hi > 180.0 {
            return Err(invalid(
                "conditioning.view_range_deg",
                format!("need -180 <= lo <= hi <= 180, got [{lo}, {hi}]"),
            ));
        }
        check_probability("conditioning.edge_probability", self.edge_probability)?;
        check_up_to("conditioning.edge_width", self.edge_width, 0.5)?;
        check_sub_range(
            "conditioning.twr_sample_range",
            self.twr_sample_range,
            self.twr_range,
        )?;
        check_sub_range(
            "conditioning.view_sample_range_deg",
            self.view_sample_range_deg,
            self.view_range_deg,
        )?;
        if let Some(c) = &self.changes {
            c.validate()?;
        }
        if let ConditioningSampling::Fixed {
            twr,
            view_offset_deg,
        } = self.sampling
        {
            check_finite("conditioning.sampling.fixed.twr", twr)?;
            check_finite(
                "conditioning.sampling.fixed.view_offset_deg",
                view_offset_deg,
            )?;
            if twr <= 0.0 {
                return Err(invalid(
                    "conditioning.sampling.fixed.twr",
                    format!("must be > 0, got {twr}"),
                ));
            }
        }
        Ok(())
    }

    /// The TWR range `Uniform` draws come from: `twr_sample_range`, else `twr_range`.
    pub fn twr_draw_range(&self) -> [f64; 2] {
        self.twr_sample_range.unwrap_or(self.twr_range)
    }

    /// The viewing-offset range `Uniform` draws come from (deg): `view_sample_range_deg`,
    /// else `view_range_deg`.
    pub fn view_draw_range_deg(&self) -> [f64; 2] {
        self.view_sample_range_deg.unwrap_or(self.view_range_deg)
    }
}

/// `sub`, when given, is finite, ordered and inside `range`.
fn check_sub_range(field: &str, sub: Option<[f64; 2]>, range: [f64; 2]) -> Result<()> {
    let Some([lo, hi]) = sub else {
        return Ok(());
    };
    check_finite(field, lo)?;
    check_finite(field, hi)?;
    if lo > hi || lo < range[0] || hi > range[1] {
        return Err(invalid(
            field,
            format!(
                "need {} <= lo <= hi <= {} (inside the range the policy encodes), got [{lo}, {hi}]",
                range[0], range[1]
            ),
        ));
    }
    Ok(())
}

/// The conditioning in effect for one environment, physical units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Conditioning {
    /// Maximum thrust-to-weight ratio (-).
    pub twr: f64,
    /// Viewing yaw offset (deg), positive = camera looks left of the gate (about world +z).
    pub view_offset_deg: f64,
}

impl Conditioning {
    /// Writes the vector of `kind` into `out` (`kind.dim()` floats).
    pub fn write(&self, kind: ConditioningKind, out: &mut [f32]) {
        match kind {
            ConditioningKind::None => {}
            ConditioningKind::Twr => out[0] = self.twr as f32,
            ConditioningKind::View => out[0] = self.view_offset_deg as f32,
            ConditioningKind::TwrView => {
                out[0] = self.twr as f32;
                out[1] = self.view_offset_deg as f32;
            }
        }
    }

    /// Reads a vector of `kind`; components the kind lacks take `default`'s values.
    pub fn read(kind: ConditioningKind, v: &[f32], default: Conditioning) -> Result<Self> {
        if v.len() != kind.dim() {
            return Err(crate::QuadsimError::Shape {
                what: "conditioning",
                expected: kind.dim(),
                got: v.len(),
            });
        }
        let mut c = default;
        match kind {
            ConditioningKind::None => {}
            ConditioningKind::Twr => c.twr = v[0] as f64,
            ConditioningKind::View => c.view_offset_deg = v[0] as f64,
            ConditioningKind::TwrView => {
                c.twr = v[0] as f64;
                c.view_offset_deg = v[1] as f64;
            }
        }
        check_finite("conditioning.twr", c.twr)?;
        check_finite("conditioning.view_offset_deg", c.view_offset_deg)?;
        if c.twr <= 0.0 {
            return Err(invalid(
                "conditioning.twr",
                format!("must be > 0, got {}", c.twr),
            ));
        }
        Ok(c)
    }

    /// Draws the conditioning of a new episode. `max_twr` is used for kinds without TWR.
    pub fn sample<R: Rng>(
        cfg: &ConditioningConfig,
        sampling: ConditioningSampling,
        max_twr: f64,
        rng: &mut R,
    ) -> Self {
        let has_twr = matches!(cfg.kind, ConditioningKind::Twr | ConditioningKind::TwrView);
        let has_view = matches!(cfg.kind, ConditioningKind::View | ConditioningKind::TwrView);
        let (twr, view) = match sampling {
            ConditioningSampling::Uniform => {
                // always draw both so the random stream does not depend on the kind
                let t = draw(rng, cfg, cfg.twr_draw_range());
                let v = draw(rng, cfg, cfg.view_draw_range_deg());
                (t, v)
            }
            ConditioningSampling::Fixed {
                twr,
                view_offset_deg,
            } => (twr, view_offset_deg),
        };
        Self {
            twr: if has_twr { twr } else { max_twr },
            view_offset_deg: if has_view { view } else { 0.0 },
        }
    }
}

impl Conditioning {
    /// One step of `dt_s` seconds of a ramp from `self` toward `target`: each component moves
    /// by at most `ramp_per_s` of its draw range's width per second ([`KnobChanges::ramp_per_s`]);
    /// `None` once `target` is reached.
    pub fn ramp_toward(
        self,
        target: Self,
        cfg: &ConditioningConfig,
        ramp_per_s: f64,
        dt_s: f64,
    ) -> (Self, Option<Self>) {
        let toward = |x: f64, to: f64, [lo, hi]: [f64; 2]| {
            let max = ramp_per_s * (hi - lo) * dt_s;
            x + (to - x).clamp(-max, max)
        };
        let next = Self {
            twr: toward(self.twr, target.twr, cfg.twr_draw_range()),
            view_offset_deg: toward(
                self.view_offset_deg,
                target.view_offset_deg,
                cfg.view_draw_range_deg(),
            ),
        };
        (next, (next != target).then_some(target))
    }

    /// The knob after one change of [`KnobChanges`] from `self`: a walk step per component,
    /// clamped into the draw ranges, or a fresh `Uniform` draw. Always draws the same count
    /// of random numbers for a given setting, whatever the kind.
    pub fn changed<R: Rng>(
        self,
        cfg: &ConditioningConfig,
        changes: &KnobChanges,
        max_twr: f64,
        rng: &mut R,
    ) -> Self {
        if changes.redraw {
            return Self::sample(cfg, ConditioningSampling::Uniform, max_twr, rng);
        }
        let has_twr = matches!(cfg.kind, ConditioningKind::Twr | ConditioningKind::TwrView);
        let has_view = matches!(cfg.kind, ConditioningKind::View | ConditioningKind::TwrView);
        let walk = |rng: &mut R, x: f64, [lo, hi]: [f64; 2]| {
            let u: f64 = rng.gen_range(-1.0..=1.0);
            (x + u * (hi - lo) * changes.max_step).clamp(lo, hi)
        };
        let twr_range = cfg.twr_draw_range();
        let mut twr = walk(rng, self.twr, twr_range);
        if let Some(f) = &changes.focus {
            // two draws whether or not the focus applies: the same count for a setting
            let (jump, u): (f64, f64) = (rng.gen(), rng.gen());
            if (f.from[0]..=f.from[1]).contains(&self.twr) && jump < f.probability {
                twr = (f.to[0] + u * (f.to[1] - f.to[0])).clamp(twr_range[0], twr_range[1]);
            }
        }
        let view = walk(rng, self.view_offset_deg, cfg.view_draw_range_deg());
        Self {
            twr: if has_twr { twr } else { self.twr },
            view_offset_deg: if has_view { view } else { self.view_offset_deg },
        }
    }
}

/// One component of a `Uniform` draw: plain uniform, or from the edge bands with probability
/// `cfg.edge_probability` (see [`ConditioningConfig::edge_probability`]).
fn draw<R: Rng>(rng: &mut R, cfg: &ConditioningConfig, r: [f64; 2]) -> f64 {
    let u = edge_mixture(rng, cfg.edge_probability, cfg.edge_width);
    r[0] + (r[1] - r[0]) * u
}

/// A draw in `[0, 1]` of the edge mixture: with probability `p` uniform on `[0, w] U [1 - w, 1]`,
/// otherwise uniform on `[0, 1]`. Draws one number when `p == 0`, three otherwise.
fn edge_mixture<R: Rng>(rng: &mut R, p: f64, w: f64) -> f64 {
    let u: f64 = rng.gen();
    if p <= 0.0 {
        return u;
    }
    if rng.gen::<f64>() >= p {
        return u;
    }
    let low = rng.gen::<f64>() < 0.5;
    if low {
        w * u
    } else {
        1.0 - w * u
    }
}

/// Uniform draw in `[r[0], r[1]]` (exactly `r[0]` when the range is empty).
pub(crate) fn uniform<R: Rng>(rng: &mut R, r: [f64; 2]) -> f64 {
    let u: f64 = rng.gen();
    r[0] + (r[1] - r[0]) * u
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn draws(cfg: &ConditioningConfig, n: usize, seed: u64) -> Vec<Conditioning> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| Conditioning::sample(cfg, cfg.sampling, 5.0, &mut rng))
            .collect()
    }

    #[test]
    fn zero_edge_probability_keeps_the_plain_uniform_stream() {
        let cfg = ConditioningConfig {
            kind: ConditioningKind::TwrView,
            ..Default::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for c in draws(&cfg, 200, 7) {
            let t = uniform(&mut rng, cfg.twr_range);
            let v = uniform(&mut rng, cfg.view_range_deg);
            assert_eq!((c.twr, c.view_offset_deg), (t, v));
        }
    }

    #[test]
    fn edge_bands_get_their_share_and_values_stay_in_range() {
        // p = 0.5, w = 0.1: P(edge band) = 0.5 + 0.5 * 0.2 = 0.6 per component
        let cfg = ConditioningConfig {
            kind: ConditioningKind::TwrView,
            edge_probability: 0.5,
            edge_width: 0.1,
            ..Default::default()
        };
        let n = 20_000;
        let (mut twr_edge, mut view_edge, mut low, mut high) = (0, 0, 0, 0);
        for c in draws(&cfg, n, 11) {
            assert!((1.6..=4.5).contains(&c.twr), "{}", c.twr);
            assert!((-45.0..=45.0).contains(&c.view_offset_deg));
            let u = (c.twr - 1.6) / 2.9;
            if !(0.1..=0.9).contains(&u) {
                twr_edge += 1;
                if u < 0.1 {
                    low += 1
                } else {
                    high += 1
                }
            }
            let u = (c.view_offset_deg + 45.0) / 90.0;
            if !(0.1..=0.9).contains(&u) {
                view_edge += 1;
            }
        }
        // binomial sd at n = 20000, p = 0.6: 0.0035; 5 sd
        for k in [twr_edge, view_edge] {
            let f = k as f64 / n as f64;
            assert!((f - 0.6).abs() < 0.018, "edge share {f}");
        }
        let f = low as f64 / (low + high) as f64;
        assert!((f - 0.5).abs() < 0.03, "low/high split {f}");
    }

    #[test]
    fn a_sample_range_maps_the_same_stream_onto_the_sub_range() {
        // the same uniform numbers as the whole range, rescaled onto [1.6, 2.0] and [-10, 5]
        let whole = ConditioningConfig {
            kind: ConditioningKind::TwrView,
            ..Default::default()
        };
        let sub = ConditioningConfig {
            twr_sample_range: Some([1.6, 2.0]),
            view_sample_range_deg: Some([-10.0, 5.0]),
            ..whole.clone()
        };
        sub.validate().unwrap();
        for (a, b) in draws(&whole, 500, 3).iter().zip(draws(&sub, 500, 3)) {
            let u = (a.twr - 1.6) / 2.9;
            assert_relative_eq!(b.twr, 1.6 + 0.4 * u, epsilon = 1e-12);
            assert!((1.6..=2.0).contains(&b.twr), "{}", b.twr);
            let u = (a.view_offset_deg + 45.0) / 90.0;
            assert_relative_eq!(b.view_offset_deg, -10.0 + 15.0 * u, epsilon = 1e-9);
        }
        // the written config names the field only when it is set
        let text = toml::to_string(&whole).unwrap();
        assert!(!text.contains("sample_range"), "{text}");
        let back: ConditioningConfig = toml::from_str(&toml::to_string(&sub).unwrap()).unwrap();
        assert_eq!(back, sub);
    }

    /// A change of one setting (a table of bad settings).
    type Change = fn(&mut KnobChanges);

    /// Asserts that `cfg` is refused with an error naming `field`.
    fn assert_refused(cfg: &ConditioningConfig, field: &str) {
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains(field), "{e}");
    }

    #[test]
    fn a_sample_range_outside_the_encoded_range_is_refused() {
        for (twr, view, field) in [
            (Some([1.5, 2.0]), None, "twr_sample_range"),
            (Some([2.0, 4.6]), None, "twr_sample_range"),
            (Some([3.0, 2.0]), None, "twr_sample_range"),
            (Some([f64::NAN, 2.0]), None, "twr_sample_range"),
            (None, Some([-50.0, 0.0]), "view_sample_range_deg"),
            (None, Some([10.0, -10.0]), "view_sample_range_deg"),
        ] {
            let cfg = ConditioningConfig {
                twr_sample_range: twr,
                view_sample_range_deg: view,
                ..Default::default()
            };
            assert_refused(&cfg, field);
        }
        // the range's own ends are allowed: a point range is a fixed value, drawn
        let cfg = ConditioningConfig {
            twr_sample_range: Some([4.5, 4.5]),
            ..Default::default()
        };
        cfg.validate().unwrap();
        assert!(draws(&cfg, 20, 1).iter().all(|c| c.twr == 4.5));
    }

    #[test]
    fn edge_options_are_validated() {
        for (p, w, field) in [
            (-0.1, 0.1, "edge_probability"),
            (1.5, 0.1, "edge_probability"),
            (f64::NAN, 0.1, "edge_probability"),
            (0.2, 0.0, "edge_width"),
            (0.2, 0.6, "edge_width"),
        ] {
            let cfg = ConditioningConfig {
                edge_probability: p,
                edge_width: w,
                ..Default::default()
            };
            assert_refused(&cfg, field);
        }
    }
    #[test]
    fn a_walk_stays_in_the_draw_range_and_steps_at_most_max_step() {
        let cfg = ConditioningConfig {
            kind: ConditioningKind::TwrView,
            twr_sample_range: Some([2.0, 4.0]),
            ..Default::default()
        };
        let ch = KnobChanges {
            max_step: 0.25,
            ..Default::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut c = Conditioning {
            twr: 3.0,
            view_offset_deg: 0.0,
        };
        let (mut moved_up, mut moved_down, mut at_edge) = (0, 0, 0);
        for _ in 0..2000 {
            let n = c.changed(&cfg, &ch, 5.0, &mut rng);
            // TWR draw range [2, 4]: steps of at most 0.25 * 2 = 0.5; view [-45, 45]: 22.5 deg
            assert!((2.0..=4.0).contains(&n.twr), "{}", n.twr);
            assert!((n.twr - c.twr).abs() <= 0.5 + 1e-12);
            assert!((-45.0..=45.0).contains(&n.view_offset_deg));
            assert!((n.view_offset_deg - c.view_offset_deg).abs() <= 22.5 + 1e-12);
            moved_up += (n.twr > c.twr) as usize;
            moved_down += (n.twr < c.twr) as usize;
            at_edge += (n.twr == 2.0 || n.twr == 4.0) as usize;
            c = n;
        }
        // a symmetric walk: both ways often, and the clamp reached now and then
        assert!(
            moved_up > 700 && moved_down > 700,
            "{moved_up} {moved_down}"
        );
        assert!(at_edge > 0);
    }

    #[test]
    fn a_walk_leaves_the_components_the_kind_lacks() {
        let cfg = ConditioningConfig::default(); // TWR only
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let c = Conditioning {
            twr: 3.0,
            view_offset_deg: 7.0,
        };
        let n = c.changed(&cfg, &KnobChanges::default(), 5.0, &mut rng);
        assert_eq!(n.view_offset_deg, 7.0);
        assert_ne!(n.twr, 3.0);
    }

    #[test]
    fn a_redraw_is_a_fresh_uniform_draw() {
        let cfg = ConditioningConfig {
            edge_probability: 0.3,
            ..Default::default()
        };
        let ch = KnobChanges {
            redraw: true,
            ..Default::default()
        };
        let c = Conditioning {
            twr: 3.0,
            view_offset_deg: 0.0,
        };
        let mut a = ChaCha8Rng::seed_from_u64(11);
        let mut b = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..100 {
            let n = c.changed(&cfg, &ch, 5.0, &mut a);
            let m = Conditioning::sample(&cfg, ConditioningSampling::Uniform, 5.0, &mut b);
            assert_eq!(n, m);
        }
    }

    #[test]
    fn a_focused_change_jumps_from_its_interval_to_its_target_at_its_rate() {
        let cfg = ConditioningConfig::default(); // TWR on [1.6, 4.5]
        let ch = KnobChanges {
            max_step: 0.05,
            focus: Some(FocusedChange {
                from: [1.6, 2.0],
                to: [2.1, 2.5],
                probability: 0.25,
            }),
            ..Default::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut jumps, n) = (0, 4000);
        for i in 0..n {
            let inside = Conditioning {
                twr: 1.6 + 0.4 * (i as f64 / n as f64),
                view_offset_deg: 0.0,
            };
            let c = inside.changed(&cfg, &ch, 5.0, &mut rng);
            // a walk step is at most 0.05 * 2.9 = 0.145; anything farther is a jump into `to`
            if (c.twr - inside.twr).abs() > 0.145 + 1e-12 {
                assert!((2.1..=2.5).contains(&c.twr), "{}", c.twr);
                jumps += 1;
            }
            // outside `from`: never a jump
            let outside = Conditioning {
                twr: 3.0,
                view_offset_deg: 0.0,
            };
            let o = outside.changed(&cfg, &ch, 5.0, &mut rng);
            assert!((o.twr - 3.0).abs() <= 0.145 + 1e-12, "{}", o.twr);
        }
        // 25 % of 4000, less the few starts near 2.0 whose jump stays within a walk step
        assert!((850..=1100).contains(&jumps), "{jumps} jumps of {n}");
        let bad = KnobChanges {
            focus: Some(FocusedChange {
                from: [2.0, 1.6],
                to: [2.1, 2.5],
                probability: 0.5,
            }),
            ..Default::default()
        };
        let cfg_bad = ConditioningConfig {
            changes: Some(bad),
            ..Default::default()
        };
        assert_refused(&cfg_bad, "changes.focus.from");
    }

    #[test]
    fn a_ramp_moves_each_component_at_its_rate_and_ends_on_the_target() {
        let cfg = ConditioningConfig {
            kind: ConditioningKind::TwrView,
            ..Default::default()
        }; // TWR [1.6, 4.5], view [-45, 45]
        let from = Conditioning {
            twr: 4.5,
            view_offset_deg: 0.0,
        };
        let to = Conditioning {
            twr: 1.6,
            view_offset_deg: 9.0,
        };
        // 1 / 2.9 of the width per second: 1 TWR/s and 90 / 2.9 deg/s; 0.02 s steps
        let (mut c, mut target) = (from, Some(to));
        let mut steps = 0;
        while let Some(t) = target {
            let (n, left) = c.ramp_toward(t, &cfg, 1.0 / 2.9, 0.02);
            assert!((c.twr - n.twr).abs() <= 0.02 + 1e-9);
            assert!((c.view_offset_deg - n.view_offset_deg).abs() <= 0.02 * 90.0 / 2.9 + 1e-9);
            (c, target) = (n, left);
            steps += 1;
        }
        assert_eq!(c, to);
        // 2.9 TWR at 1 TWR/s: 2.9 s, 145 steps (the view offset arrives after 0.29 s)
        assert!((144..=146).contains(&steps), "{steps}");
    }

    #[test]
    fn knob_change_settings_are_validated() {
        // the default changes with one setting changed -> the field the error names
        let cases: [(Change, &str); 7] = [
            (|k| k.ramp_per_s = Some(0.0), "changes.ramp_per_s"),
            (|k| k.ramp_per_s = Some(f64::INFINITY), "changes.ramp_per_s"),
            (|k| k.every_s = 0.0, "changes.every_s"),
            (|k| k.every_s = f64::NAN, "changes.every_s"),
            (|k| k.probability = 1.5, "changes.probability"),
            (|k| k.max_step = 0.0, "changes.max_step"),
            (|k| k.max_step = 1.01, "changes.max_step"),
        ];
        for (change, field) in cases {
            let mut bad = KnobChanges::default();
            change(&mut bad);
            let cfg = ConditioningConfig {
                changes: Some(bad),
                ..Default::default()
            };
            assert_refused(&cfg, field);
        }
        assert_eq!(KnobChanges::default().period_steps(50.0), 100);
        let short = KnobChanges {
            every_s: 0.001,
            ..Default::default()
        };
        assert_eq!(short.period_steps(50.0), 1);
    }
}
