//! Pure-Rust core of hkmatch: exact L∞ and L2 nearest neighbours, heat-kernel maps,
//! landmark search, dense-map propagation and mesh geodesics between vertex pairs.
//!
//! All entry points validate their inputs and return [`CoreError`] rather than
//! panicking; `threads: None` runs in rayon's global pool, `Some(n)` in a
//! dedicated pool of `n` threads. Results do not depend on the thread count.

pub mod cholesky;
pub mod error;
pub mod fmap;
pub mod geodesic;
mod graph;
pub mod hkm;
pub mod l2;
#[cfg(target_arch = "x86_64")]
mod l2_fused;
pub mod l2_grouped;
pub mod linf;
pub mod ordering;
pub mod pool;

pub use cholesky::{csr_matmul, Ordering, SparseCholesky};
pub use error::{CoreError, Result};
pub use fmap::orientation_operators;
pub use geodesic::{pair_geodesic, EdgeGraph, PairDistances};
pub use hkm::{heat_kernel_map, landmark_energies, propagate, Spectrum};
pub use l2::{l2_descend, l2_descend_strided, l2_nearest};
pub use l2_grouped::{l2_groups, l2_nearest_grouped};
pub use linf::{linf_nearest, LinfTree};
pub use pool::check_threads;
