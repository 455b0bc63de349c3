//! The error type of the pure core. Every fallible core function returns [`Result`].
//!
//! The Python glue (`python.rs`) maps each variant to a typed Python exception; no core
//! function panics on user input.

/// What went wrong, with the name of the offending argument where there is one.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GanlocError {
    /// Array shapes that do not fit together or do not fit the operation.
    #[error("{arg}: {msg}")]
    Shape {
        /// The argument whose shape is wrong.
        arg: &'static str,
        /// What was expected and what was found.
        msg: String,
    },
    /// A scalar parameter outside its allowed range.
    #[error("{arg}: {msg}")]
    Parameter {
        /// The parameter.
        arg: &'static str,
        /// The allowed range and the value given.
        msg: String,
    },
    /// NaN or infinite values in an input array.
    #[error("{arg}: {msg}")]
    NonFinite {
        /// The argument that holds the value.
        arg: &'static str,
        /// Where the first such value was found.
        msg: String,
    },
    /// The caller asked the computation to stop (e.g. Ctrl-C in Python).
    #[error("interrupted")]
    Interrupted,
}

impl GanlocError {
    /// A [`GanlocError::Shape`] for `arg`.
    pub fn shape(arg: &'static str, msg: impl Into<String>) -> Self {
        Self::Shape { arg, msg: msg.into() }
    }

    /// A [`GanlocError::Parameter`] for `arg`.
    pub fn parameter(arg: &'static str, msg: impl Into<String>) -> Self {
        Self::Parameter { arg, msg: msg.into() }
    }

    /// A [`GanlocError::NonFinite`] for `arg`.
    pub fn non_finite(arg: &'static str, msg: impl Into<String>) -> Self {
        Self::NonFinite { arg, msg: msg.into() }
    }
}

/// The result type of the core.
pub type Result<T> = std::result::Result<T, GanlocError>;
