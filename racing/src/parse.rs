//! Parsers of the text forms users type (tracks, knob kinds, ranges, lists), shared by the
//! command line and the run configs.

use crate::RacingError;
use std::path::PathBuf;

use quadsim::{BuiltinTrack, ConditioningKind, TrackSource};

/// Parses a track argument: a built-in name (`split-s`, `square`, `figure-8`, case and
/// `-`/`_` insensitive) or else a path to a track TOML file.
pub fn parse_track(s: &str) -> TrackSource {
    let k: String = s
        .to_ascii_lowercase()
        .chars()
        .filter(|c| *c != '-' && *c != '_')
        .collect();
    match k.as_str() {
        "splits" => TrackSource::Builtin(BuiltinTrack::SplitS),
        "square" => TrackSource::Builtin(BuiltinTrack::Square),
        "figure8" | "fig8" => TrackSource::Builtin(BuiltinTrack::Figure8),
        _ => TrackSource::File(PathBuf::from(s)),
    }
}

/// A short name for a track source (for file names and tables).
pub fn track_name(t: &TrackSource) -> String {
    match t {
        TrackSource::Builtin(BuiltinTrack::SplitS) => "split-s".into(),
        TrackSource::Builtin(BuiltinTrack::Square) => "square".into(),
        TrackSource::Builtin(BuiltinTrack::Figure8) => "figure-8".into(),
        TrackSource::File(p) => p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "track".into()),
        TrackSource::Inline(t) => t.name.clone(),
    }
}

/// Parses a conditioning kind: `twr`, `view`, `twr-view` (or `both`), `none`.
pub fn parse_cond_kind(s: &str) -> Result<ConditioningKind, RacingError> {
    match s.to_ascii_lowercase().replace('_', "-").as_str() {
        "twr" => Ok(ConditioningKind::Twr),
        "view" => Ok(ConditioningKind::View),
        "twr-view" | "both" | "twr+view" => Ok(ConditioningKind::TwrView),
        "none" => Ok(ConditioningKind::None),
        _ => Err(RacingError::Input(format!(
            "unknown conditioning `{s}`; expected twr, view, twr-view or none"
        ))),
    }
}

/// Parses `lo,hi` into an ordered pair of finite numbers.
pub fn parse_range(s: &str) -> Result<[f64; 2], RacingError> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| RacingError::Input(format!("expected `lo,hi`, got `{s}`")))?;
    let lo: f64 = a
        .trim()
        .parse()
        .map_err(|_| RacingError::Input(format!("`{a}` is not a number")))?;
    let hi: f64 = b
        .trim()
        .parse()
        .map_err(|_| RacingError::Input(format!("`{b}` is not a number")))?;
    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
        return Err(RacingError::Input(format!(
            "need finite lo <= hi, got `{s}`"
        )));
    }
    Ok([lo, hi])
}

/// Parses a comma-separated list of finite numbers (empty items are skipped). A list with no
/// number at all (`""`, `","`) is an error: it would evaluate nothing and print NaN figures.
pub fn parse_list(s: &str) -> Result<Vec<f64>, RacingError> {
    let v: Vec<f64> = s
        .split(',')
        .filter(|x| !x.trim().is_empty())
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| RacingError::Input(format!("`{x}` is not a finite number")))
        })
        .collect::<Result<_, _>>()?;
    if v.is_empty() {
        return Err(RacingError::Input(format!(
            "`{s}` holds no number; expected e.g. `1.8,2.7,3.6`"
        )));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tracks_and_kinds_parse() {
        assert_eq!(
            parse_track("Split-S"),
            TrackSource::Builtin(BuiltinTrack::SplitS)
        );
        assert_eq!(
            parse_track("figure_8"),
            TrackSource::Builtin(BuiltinTrack::Figure8)
        );
        assert_eq!(parse_track("my.toml"), TrackSource::File("my.toml".into()));
        assert_eq!(track_name(&parse_track("square")), "square");
        assert_eq!(parse_cond_kind("both").unwrap(), ConditioningKind::TwrView);
        assert!(parse_cond_kind("speed").is_err());
    }

    #[test]
    fn ranges_and_lists() {
        assert_eq!(parse_range("1.6, 4.5").unwrap(), [1.6, 4.5]);
        assert!(parse_range("4.5,1.6").is_err());
        assert!(parse_range("1").is_err());
        assert_eq!(parse_list("1.8,2.7,").unwrap(), vec![1.8, 2.7]);
        assert!(parse_list("1,x").is_err());
        // `eval --values ,` printed a table of NaN
        assert!(parse_list(",").is_err());
        assert!(parse_list("").is_err());
        assert!(parse_list("nan").is_err());
    }
}
