//! Running work in rayon's global pool or in a dedicated pool of `n` threads.

use crate::error::{CoreError, Result};

/// Check a user-supplied thread count (`None` = rayon's global pool).
pub fn check_threads(threads: Option<i64>) -> Result<Option<usize>> {
    match threads {
        None => Ok(None),
        Some(n) if n >= 1 => Ok(Some(n as usize)),
        Some(n) => Err(CoreError::Threads(n)),
    }
}

/// Run `f` in rayon's global pool (`None`) or inside a fresh pool of `n` threads.
pub fn run_in_pool<R, F>(threads: Option<usize>, f: F) -> Result<R>
where
    R: Send,
    F: FnOnce() -> Result<R> + Send,
{
    match threads {
        None => f(),
        Some(0) => Err(CoreError::Threads(0)),
        Some(n) => {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .map_err(|e| CoreError::ThreadPool(e.to_string()))?;
            pool.install(f)
        }
    }
}
