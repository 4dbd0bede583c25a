//! The one error type of the core.

use thiserror::Error;

/// Everything that can go wrong in the core; every variant names the argument at fault.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CoreError {
    /// A generic shape / value problem: "`{name}` {reason}".
    #[error("`{name}` {reason}")]
    Invalid {
        /// The offending argument.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// NaN or infinity in an input that must be finite.
    #[error("`{name}` must be finite, but element {pos} is {value}")]
    NonFinite {
        /// The offending argument.
        name: &'static str,
        /// Flat (C-order) position of the first bad element.
        pos: usize,
        /// The bad value.
        value: f64,
    },
    /// A vertex id outside `0..n`.
    #[error("`{name}` contains vertex id {id} but {shape} has {n} vertices")]
    IndexOutOfRange {
        /// The offending argument.
        name: &'static str,
        /// The bad id.
        id: i64,
        /// Number of vertices of the shape it refers to.
        n: usize,
        /// Which shape ("the shape", "the source shape", ...).
        shape: &'static str,
    },
    /// `threads` must be at least 1.
    #[error("`threads` must be None or an integer >= 1, got {0}")]
    Threads(i64),
    /// The rayon pool could not be created.
    #[error("could not create a thread pool: {0}")]
    ThreadPool(String),
}

/// Shorthand for results of the core.
pub type Result<T> = std::result::Result<T, CoreError>;

pub(crate) fn invalid(name: &'static str, reason: impl Into<String>) -> CoreError {
    CoreError::Invalid {
        name,
        reason: reason.into(),
    }
}

/// Error unless every value of `x` is finite.
pub(crate) fn check_finite(name: &'static str, x: &[f64]) -> Result<()> {
    match x.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(pos) => Err(CoreError::NonFinite {
            name,
            pos,
            value: x[pos],
        }),
    }
}

/// Convert vertex ids to `usize`, checking `0 <= id < n`.
pub(crate) fn check_ids(
    name: &'static str,
    ids: &[i64],
    n: usize,
    shape: &'static str,
) -> Result<Vec<usize>> {
    ids.iter()
        .map(|&id| {
            if id >= 0 && (id as u64) < n as u64 {
                Ok(id as usize)
            } else {
                Err(CoreError::IndexOutOfRange { name, id, n, shape })
            }
        })
        .collect()
}
