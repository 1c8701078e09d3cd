//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong when loading or validating simulator inputs.
///
/// Bad user input (a parameter file, a track file, a command CSV) always ends up here;
/// the simulator never panics on it.
#[derive(Debug, thiserror::Error)]
pub enum QuadsimError {
    /// A configuration value is out of its physical or logical range.
    #[error("invalid value for `{field}`: {reason}")]
    InvalidValue {
        /// Dotted path of the offending field, e.g. `params.mass` or `gates[2].opening`.
        field: String,
        /// What is wrong with it, including the value.
        reason: String,
    },
    /// A TOML document could not be parsed (syntax error, wrong type, unknown field).
    #[error("TOML parse error{}: {message}", path.as_ref().map(|p| format!(" in {}", p.display())).unwrap_or_default())]
    Toml {
        /// File the document came from, if any.
        path: Option<PathBuf>,
        /// The parser's message, which names the field and the line.
        message: String,
    },
    /// A file could not be read or written.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A CSV input is malformed.
    #[error("CSV error at line {line}: {message}")]
    Csv {
        /// 1-based line number in the input (the header is line 1).
        line: u64,
        /// What is wrong.
        message: String,
    },
    /// Writing an output failed.
    #[error("write failed: {message}")]
    Write {
        /// What failed.
        message: String,
    },
    /// A slice passed to the simulator has the wrong length.
    #[error("wrong length for {what}: expected {expected}, got {got}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, QuadsimError>;

/// Builds an [`QuadsimError::InvalidValue`].
pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> QuadsimError {
    QuadsimError::InvalidValue {
        field: field.into(),
        reason: reason.into(),
    }
}

/// `e` with `p` put before its field name (a nested section's error named from the top,
/// e.g. `mass` -> `params.mass`); other errors unchanged.
pub(crate) fn prefix(e: QuadsimError, p: &str) -> QuadsimError {
    match e {
        QuadsimError::InvalidValue { field, reason } => QuadsimError::InvalidValue {
            field: format!("{p}{field}"),
            reason,
        },
        other => other,
    }
}

/// Checks that `v` is finite.
pub(crate) fn check_finite(field: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(invalid(field, format!("must be finite, got {v}")))
    }
}

/// Checks that `v` is finite and strictly positive.
pub(crate) fn check_positive(field: &str, v: f64) -> Result<()> {
    check_finite(field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(invalid(field, format!("must be > 0, got {v}")))
    }
}

/// Checks that `v` is finite and non-negative.
pub(crate) fn check_non_negative(field: &str, v: f64) -> Result<()> {
    check_finite(field, v)?;
    if v >= 0.0 {
        Ok(())
    } else {
        Err(invalid(field, format!("must be >= 0, got {v}")))
    }
}

/// Checks that `v` is finite and in `[lo, hi]` (the range in which the value means something).
pub(crate) fn check_range(field: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    check_finite(field, v)?;
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("must be in [{lo:e}, {hi:e}], got {v:e}"),
        ))
    }
}

/// Checks that `v` is a probability: finite and in `[0, 1]`.
pub(crate) fn check_probability(field: &str, v: f64) -> Result<()> {
    check_in(field, v, "[0, 1]", (0.0..=1.0).contains(&v))
}

/// Checks that `v` is finite and in `(0, hi]`.
pub(crate) fn check_up_to(field: &str, v: f64, hi: f64) -> Result<()> {
    check_in(field, v, &format!("(0, {hi}]"), v > 0.0 && v <= hi)
}

/// Checks that `v` is finite and `inside` (whether it lies in the interval written `range`).
fn check_in(field: &str, v: f64, range: &str, inside: bool) -> Result<()> {
    check_finite(field, v)?;
    if inside {
        Ok(())
    } else {
        Err(invalid(field, format!("must be in {range}, got {v}")))
    }
}

/// Checks that every component is finite.
pub(crate) fn check_finite_slice(field: &str, v: &[f64]) -> Result<()> {
    for (i, x) in v.iter().enumerate() {
        check_finite(&format!("{field}[{i}]"), *x)?;
    }
    Ok(())
}

/// Parses a TOML string into `T`, mapping errors to [`QuadsimError::Toml`].
pub(crate) fn from_toml<T: serde::de::DeserializeOwned>(
    s: &str,
    path: Option<PathBuf>,
) -> Result<T> {
    toml::from_str(s).map_err(|e| QuadsimError::Toml {
        path,
        message: e.to_string(),
    })
}

/// Reads the TOML file `path` into `T` ([`read_file`], then [`from_toml`] naming the file).
pub(crate) fn read_toml<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> Result<T> {
    from_toml(&read_file(path)?, Some(path.to_path_buf()))
}

/// `v` once `check` accepts it (a parsed input and its `validate`).
pub(crate) fn validated<T>(v: T, check: impl FnOnce(&T) -> Result<()>) -> Result<T> {
    check(&v)?;
    Ok(v)
}

/// Reads a file to a string, mapping errors to [`QuadsimError::Io`].
pub(crate) fn read_file(path: &std::path::Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|source| QuadsimError::Io {
        path: path.to_path_buf(),
        source,
    })
}
