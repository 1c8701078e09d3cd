//! The error type.

use alloc::string::String;
use alloc::vec::Vec;
use core::fmt;

/// Errors from loading a policy file or running the forward.
///
/// The variants a call of [`crate::Policy::act`] or [`crate::Policy::mean`] can return
/// ([`Error::Length`], [`Error::NonFiniteInput`], [`Error::KnobOutOfRange`],
/// [`Error::NonFiniteAction`]) hold no heap data: building them allocates nothing.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum Error {
    /// A slice has the wrong length.
    Length {
        /// Which slice: `"observation"`, `"conditioning"`, `"action"`, or a batch of them.
        what: &'static str,
        /// The length it must have.
        expected: usize,
        /// The length it has.
        got: usize,
    },
    /// An observation or knob value is NaN or infinite.
    NonFiniteInput {
        /// `"observation"` or `"conditioning"`.
        what: &'static str,
        /// Index of the first non-finite entry.
        index: usize,
        /// That entry.
        value: f32,
    },
    /// A knob lies outside its trained range and [`crate::OutOfRange::Error`] is set.
    KnobOutOfRange {
        /// Which conditioning dimension.
        index: usize,
        /// The value passed.
        value: f32,
        /// The trained range's lower end.
        lo: f32,
        /// The trained range's upper end.
        hi: f32,
    },
    /// The network computed a non-finite action from finite inputs (inputs so large that the
    /// arithmetic overflowed).
    NonFiniteAction {
        /// Index of the first non-finite action component.
        index: usize,
    },
    /// The bytes are not a valid safetensors file (what the `safetensors` parser said).
    Format(String),
    /// The file's metadata lacks a key or holds a value that does not parse.
    Metadata {
        /// The metadata key (`format`, `kind` or `config`).
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The caller's observation layout is not the one the policy file records
    /// ([`crate::Policy::check_observation_layout`]).
    ObservationLayout(String),
    /// The configuration is outside its documented domain.
    InvalidConfig(String),
    /// A tensor the configuration needs is missing.
    MissingTensor(String),
    /// A tensor is not used by the configuration (a file of another architecture?).
    UnexpectedTensor(String),
    /// A tensor has another shape than the configuration needs, or data of another length
    /// than its shape.
    TensorShape {
        /// The tensor.
        name: String,
        /// The shape the configuration needs.
        expected: Vec<usize>,
        /// The shape given.
        found: Vec<usize>,
    },
    /// A tensor is stored in another dtype than `F32`.
    TensorDtype {
        /// The tensor.
        name: String,
        /// The dtype in the file.
        dtype: String,
    },
    /// A weight is NaN or infinite (a corrupt file or a diverged training).
    NonFiniteWeight {
        /// The tensor.
        name: String,
        /// Flat index of the first non-finite entry.
        index: usize,
        /// That entry.
        value: f32,
    },
    /// A setting is outside its domain (action bounds not finite or `lo > hi`, a kernel
    /// this CPU lacks).
    InvalidSetting(&'static str),
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Length {
                what,
                expected,
                got,
            } => write!(f, "{what} has length {got}, expected {expected}"),
            Error::NonFiniteInput { what, index, value } => {
                write!(f, "{what}[{index}] = {value} is not finite")
            }
            Error::KnobOutOfRange {
                index,
                value,
                lo,
                hi,
            } => write!(
                f,
                "conditioning[{index}] = {value} is outside the trained range [{lo}, {hi}]"
            ),
            Error::NonFiniteAction { index } => write!(
                f,
                "action[{index}] is not finite (the inputs overflowed the network's arithmetic)"
            ),
            Error::Format(reason) => write!(f, "not a valid safetensors file: {reason}"),
            Error::Metadata { key, reason } => write!(f, "bad metadata `{key}`: {reason}"),
            Error::ObservationLayout(reason) => write!(f, "another observation layout: {reason}"),
            Error::InvalidConfig(reason) => write!(f, "invalid configuration: {reason}"),
            Error::MissingTensor(name) => write!(f, "missing tensor `{name}`"),
            Error::UnexpectedTensor(name) => write!(
                f,
                "unexpected tensor `{name}` (file written by another architecture?)"
            ),
            Error::TensorShape {
                name,
                expected,
                found,
            } => write!(
                f,
                "tensor `{name}` has shape {found:?} (or data of another length), expected {expected:?}"
            ),
            Error::TensorDtype { name, dtype } => {
                write!(f, "tensor `{name}` is {dtype}, expected F32")
            }
            Error::NonFiniteWeight { name, index, value } => write!(
                f,
                "tensor `{name}` holds a non-finite value ({value} at flat index {index})"
            ),
            Error::InvalidSetting(what) => write!(f, "invalid setting: {what}"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for Error {}

/// Result alias of this crate.
pub type Result<T> = core::result::Result<T, Error>;
