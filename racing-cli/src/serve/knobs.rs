//! The knobs of a live flight: one slider per component of the policy's conditioning vector
//! `zeta` (quadsim's conditioning module), each limited to the range the policy was trained on.
//!
//! | kind | knobs |
//! |---|---|
//! | `twr` | `twr` (-, max thrust-to-weight ratio) in `twr_range` |
//! | `view` | `view_offset_deg` (deg) in `view_range_deg` |
//! | `twr_view` | both, in that order |
//! | `none` | none |
//!
//! A value from a viewer is clamped into the trained range: outside it the policy was never
//! trained, and the page's sliders cannot go there anyway, so only a hand-written client can
//! ask for it.

use quadsim::{ConditioningConfig, ConditioningKind};
use serde::{Deserialize, Serialize};

/// Which conditioning component a knob turns; viewers name it `twr` or `view_offset_deg`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KnobId {
    /// Maximum thrust-to-weight ratio (-).
    Twr,
    /// Viewing yaw offset (deg).
    ViewOffsetDeg,
}

impl KnobId {
    /// The name viewers use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Twr => "twr",
            Self::ViewOffsetDeg => "view_offset_deg",
        }
    }
}

/// One knob: a component of the conditioning vector and its trained range.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Knob {
    /// Which component; in JSON `"name": "twr"` or `"name": "view_offset_deg"`.
    #[serde(rename = "name")]
    pub id: KnobId,
    /// Label for the page, e.g. `max TWR`.
    pub label: String,
    /// Unit, `-` for a ratio.
    pub unit: String,
    /// Lower end of the trained range (the unit above).
    pub min: f64,
    /// Upper end of the trained range.
    pub max: f64,
    /// Slider resolution: 0.05 for TWR, 1 deg for the view offset.
    pub step: f64,
}

/// Why a knob request was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum KnobError {
    /// No knob has this name.
    #[error("no knob `{name}`; this policy's knobs: {known}")]
    Unknown {
        /// The name asked for.
        name: String,
        /// The names there are, comma-separated (`none` when the policy has no knob).
        known: String,
    },
    /// The value is NaN or infinite.
    #[error("knob `{name}`: value {value} is not a finite number")]
    NotFinite {
        /// The knob.
        name: String,
        /// The value asked for.
        value: f64,
    },
}

/// The knobs of one policy, in conditioning-vector order.
#[derive(Clone, Debug, PartialEq)]
pub struct Knobs {
    knobs: Vec<Knob>,
}

impl Knobs {
    /// The knobs of a conditioning configuration (kind and trained ranges).
    pub fn from_config(cfg: &ConditioningConfig) -> Self {
        let twr = || Knob {
            id: KnobId::Twr,
            label: "max TWR".into(),
            unit: "-".into(),
            min: cfg.twr_range[0],
            max: cfg.twr_range[1],
            step: 0.05,
        };
        let view = || Knob {
            id: KnobId::ViewOffsetDeg,
            label: "viewing offset".into(),
            unit: "deg".into(),
            min: cfg.view_range_deg[0],
            max: cfg.view_range_deg[1],
            step: 1.0,
        };
        let knobs = match cfg.kind {
            ConditioningKind::None => vec![],
            ConditioningKind::Twr => vec![twr()],
            ConditioningKind::View => vec![view()],
            ConditioningKind::TwrView => vec![twr(), view()],
        };
        Self { knobs }
    }

    /// The knobs, in conditioning-vector order.
    pub fn list(&self) -> &[Knob] {
        &self.knobs
    }

    /// The conditioning vector a flight starts with: the top of the TWR range (the most agile
    /// flight the policy knows) and a view offset of 0 deg (looking at the next gate), clamped
    /// into the view range.
    pub fn initial(&self) -> Vec<f32> {
        self.knobs
            .iter()
            .map(|k| match k.id {
                KnobId::Twr => k.max as f32,
                KnobId::ViewOffsetDeg => 0f64.clamp(k.min, k.max) as f32,
            })
            .collect()
    }

    /// Sets knob `name` in the conditioning vector `values` to `value` clamped into its
    /// trained range, and returns the value set.
    ///
    /// # Shapes
    /// `values`: one float per knob (`self.list().len()`).
    pub fn set(&self, values: &mut [f32], name: &str, value: f64) -> Result<f32, KnobError> {
        let (i, knob) = self
            .knobs
            .iter()
            .enumerate()
            .find(|(_, k)| k.id.name() == name)
            .ok_or_else(|| KnobError::Unknown {
                name: name.to_string(),
                known: self.names(),
            })?;
        if !value.is_finite() {
            return Err(KnobError::NotFinite {
                name: name.to_string(),
                value,
            });
        }
        let v = value.clamp(knob.min, knob.max) as f32;
        // `values` has one entry per knob (the caller built it with `initial`); a shorter
        // vector is left alone rather than indexed out of bounds.
        if let Some(slot) = values.get_mut(i) {
            *slot = v;
        }
        Ok(v)
    }

    fn names(&self) -> String {
        if self.knobs.is_empty() {
            "none".into()
        } else {
            let names: Vec<&str> = self.knobs.iter().map(|k| k.id.name()).collect();
            names.join(", ")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(kind: ConditioningKind) -> ConditioningConfig {
        ConditioningConfig {
            kind,
            ..ConditioningConfig::default()
        }
    }

    #[test]
    fn one_knob_per_conditioning_component() {
        let names = |k: ConditioningKind| -> Vec<&str> {
            let knobs = Knobs::from_config(&cfg(k));
            knobs.list().iter().map(|k| k.id.name()).collect()
        };
        assert!(names(ConditioningKind::None).is_empty());
        assert_eq!(names(ConditioningKind::Twr), ["twr"]);
        assert_eq!(names(ConditioningKind::View), ["view_offset_deg"]);
        assert_eq!(names(ConditioningKind::TwrView), ["twr", "view_offset_deg"]);
    }

    #[test]
    fn knobs_are_named_in_json_as_viewers_name_them() {
        let knobs = Knobs::from_config(&cfg(ConditioningKind::View));
        let k = &knobs.list()[0];
        let json = serde_json::to_string(k).unwrap();
        assert!(
            json.starts_with(r#"{"name":"view_offset_deg","label""#),
            "{json}"
        );
        assert_eq!(&serde_json::from_str::<Knob>(&json).unwrap(), k);
    }

    #[test]
    fn starts_at_the_top_twr_and_zero_offset() {
        let k = Knobs::from_config(&cfg(ConditioningKind::TwrView));
        assert_eq!(k.initial(), vec![4.5, 0.0]);
        // a view range that excludes 0 starts at its nearest end
        let mut c = cfg(ConditioningKind::View);
        c.view_range_deg = [10.0, 40.0];
        assert_eq!(Knobs::from_config(&c).initial(), vec![10.0]);
    }

    #[test]
    fn values_are_clamped_to_the_trained_range() {
        let k = Knobs::from_config(&cfg(ConditioningKind::TwrView));
        let mut v = k.initial();
        assert_eq!(k.set(&mut v, "twr", 2.5).unwrap(), 2.5);
        assert_eq!(k.set(&mut v, "twr", 9.0).unwrap(), 4.5);
        assert_eq!(k.set(&mut v, "view_offset_deg", -90.0).unwrap(), -45.0);
        assert_eq!(v, vec![4.5, -45.0]);
        assert_eq!(k.set(&mut v, "twr", 0.1).unwrap(), 1.6);
        assert_eq!(v, vec![1.6, -45.0]);
    }

    #[test]
    fn bad_requests_name_the_problem_and_change_nothing() {
        let k = Knobs::from_config(&cfg(ConditioningKind::Twr));
        let mut v = k.initial();
        let e = k.set(&mut v, "speed", 1.0).unwrap_err();
        assert_eq!(e.to_string(), "no knob `speed`; this policy's knobs: twr");
        let e = k.set(&mut v, "twr", f64::NAN).unwrap_err();
        assert!(matches!(e, KnobError::NotFinite { .. }), "{e}");
        assert_eq!(v, vec![4.5]);
        let none = Knobs::from_config(&cfg(ConditioningKind::None));
        let e = none.set(&mut [], "twr", 2.0).unwrap_err();
        assert!(e.to_string().ends_with("knobs: none"), "{e}");
    }
}
