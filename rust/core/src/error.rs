//! The one error type of the numerical core. Every message names the argument and the offending value, so the
//! Python layer can pass it on unchanged.

use thiserror::Error;

/// Errors returned by the core; nothing a caller passes in makes the core panic.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CoreError {
    /// An array has the wrong length or shape, or two lengths that must agree do not.
    #[error("{name} has shape {got}, expected {expected}")]
    Dimension {
        name: &'static str,
        expected: String,
        got: String,
    },
    /// A scalar or an array element is out of its allowed range.
    #[error("{name} = {value} is invalid: {reason}")]
    InvalidArgument {
        name: &'static str,
        value: String,
        reason: String,
    },
    /// Data that must be finite hold NaN or infinity.
    #[error("{name} holds a non-finite value {value} at {index}")]
    NotFinite {
        name: &'static str,
        index: String,
        value: f64,
    },
    /// A linear system could not be solved, not even by the pseudo-inverse fall-back.
    #[error("{name} is singular or ill-posed: {reason}")]
    Singular { name: &'static str, reason: String },
    /// The data hold nothing to estimate from (for example an input without usable excitation).
    #[error("{reason}")]
    NotIdentifiable { reason: String },
}

pub type Result<T> = std::result::Result<T, CoreError>;

/// `Err(Dimension)` unless `len == expected`.
pub(crate) fn check_len(name: &'static str, len: usize, expected: usize) -> Result<()> {
    if len == expected {
        Ok(())
    } else {
        Err(CoreError::Dimension {
            name,
            expected: format!("({expected},)"),
            got: format!("({len},)"),
        })
    }
}

/// `Err(Dimension)` unless a row-major buffer of `len` values holds `rows` x `cols`.
pub(crate) fn check_shape(name: &'static str, len: usize, rows: usize, cols: usize) -> Result<()> {
    if rows.checked_mul(cols) == Some(len) {
        Ok(())
    } else {
        Err(CoreError::Dimension {
            name,
            expected: format!("({rows}, {cols}) = {} values", rows.saturating_mul(cols)),
            got: format!("{len} values"),
        })
    }
}

/// `Err(NotFinite)` at the first non-finite value; `cols` only shapes the reported index.
pub(crate) fn check_finite(name: &'static str, values: &[f64], cols: usize) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(pos) => Err(CoreError::NotFinite {
            name,
            index: if cols > 1 {
                format!("[{}, {}]", pos / cols, pos % cols)
            } else {
                format!("[{pos}]")
            },
            value: values[pos],
        }),
    }
}
