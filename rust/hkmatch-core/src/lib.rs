//! Pure-Rust core of hkmatch: exact L∞ nearest neighbours, heat-kernel maps,
//! landmark search, dense-map propagation and mesh geodesics between vertex pairs.

pub mod error;
pub mod linf;
pub mod pool;

pub use error::{CoreError, Result};
pub use linf::{linf_nearest, LinfTree};
