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

    /// A [`GanlocError::Parameter`] for a string option `arg` that is none of `names`:
    /// `must be 'a' or 'b', got "x"`.
    pub fn unknown_name(arg: &'static str, names: &[&str], got: &str) -> Self {
        let quoted: Vec<String> = names.iter().map(|n| format!("'{n}'")).collect();
        let list = match quoted.split_last() {
            Some((last, rest)) if !rest.is_empty() => format!("{} or {last}", rest.join(", ")),
            _ => quoted.concat(),
        };
        Self::parameter(arg, format!("must be {list}, got {got:?}"))
    }
}

/// `FromStr` for an enum of options named by strings: `$arg` is the parameter the error
/// names, and each variant is listed with its spellings (the error shows the first).
macro_rules! named_options {
    ($t:ty, $arg:literal, { $($name:literal $(| $alias:literal)* => $v:ident),+ $(,)? }) => {
        impl std::str::FromStr for $t {
            type Err = $crate::error::GanlocError;

            fn from_str(s: &str) -> $crate::error::Result<Self> {
                match s {
                    $($name $(| $alias)* => Ok(Self::$v),)+
                    other => Err($crate::error::GanlocError::unknown_name($arg, &[$($name),+], other)),
                }
            }
        }
    };
}
pub(crate) use named_options;

/// The result type of the core.
pub type Result<T> = std::result::Result<T, GanlocError>;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seqslam::{Border, SeqWindow};
    use crate::ssim::Window;

    #[test]
    fn named_options_parse_and_list_their_names() {
        let e = |r: Result<Window>| r.expect_err("unknown").to_string();
        assert_eq!(e("box".parse()), "window: must be 'gaussian' or 'uniform', got \"box\"");
        assert_eq!("uniform".parse::<Window>(), Ok(Window::Uniform));
        assert_eq!("centered".parse::<SeqWindow>(), Ok(SeqWindow::Centred));
        let b = "end".parse::<Border>().expect_err("unknown").to_string();
        assert_eq!(b, "border: must be 'truncate' or 'skip', got \"end\"");
        assert_eq!(GanlocError::unknown_name("x", &["a"], "b").to_string(), "x: must be 'a', got \"b\"");
        assert_eq!(
            GanlocError::unknown_name("x", &["a", "b", "c"], "d").to_string(),
            "x: must be 'a', 'b' or 'c', got \"d\""
        );
    }
}
