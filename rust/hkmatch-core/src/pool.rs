//! Running work in rayon's global pool or in a dedicated pool of `n` threads.

use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::Arc;

use crate::error::{CoreError, Result};

/// Check a user-supplied thread count (`None` = rayon's global pool).
pub fn check_threads(threads: Option<i64>) -> Result<Option<usize>> {
    match threads {
        None => Ok(None),
        Some(n) if n >= 1 => Ok(Some(n as usize)),
        Some(n) => Err(CoreError::Threads(n)),
    }
}

thread_local! {
    /// The pools of the calling thread, by size: built once, reused by every call.
    static POOLS: RefCell<HashMap<usize, Arc<rayon::ThreadPool>>> = RefCell::new(HashMap::new());
}

/// The calling thread's pool of `n` threads (built on first use).
///
/// Per calling thread, so that two threads of a program that each ask for `n`
/// threads (a batch running pairs side by side) get `n` each, as they would from
/// fresh pools; building a pool costs about half a millisecond, which the many
/// small calls of one match used to pay every time.
fn pool(n: usize) -> Result<Arc<rayon::ThreadPool>> {
    POOLS.with(|pools| {
        if let Some(p) = pools.borrow().get(&n) {
            return Ok(Arc::clone(p));
        }
        let p = Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .map_err(|e| CoreError::ThreadPool(e.to_string()))?,
        );
        pools.borrow_mut().insert(n, Arc::clone(&p));
        Ok(p)
    })
}

/// Run `f` in rayon's global pool (`None`) or in the calling thread's pool of `n` threads.
pub fn run_in_pool<R, F>(threads: Option<usize>, f: F) -> Result<R>
where
    R: Send,
    F: FnOnce() -> Result<R> + Send,
{
    match threads {
        None => f(),
        Some(0) => Err(CoreError::Threads(0)),
        Some(n) => pool(n)?.install(f),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_reuses_its_pool_and_another_thread_gets_its_own() {
        let sizes = || run_in_pool(Some(3), || Ok(rayon::current_num_threads())).unwrap();
        assert_eq!(sizes(), 3);
        assert_eq!(sizes(), 3);
        let here = pool(3).unwrap();
        assert!(Arc::ptr_eq(&here, &pool(3).unwrap()));
        assert!(!Arc::ptr_eq(&here, &pool(2).unwrap()));
        let there = std::thread::spawn(move || (sizes(), Arc::as_ptr(&pool(3).unwrap()) as usize))
            .join()
            .unwrap();
        assert_eq!(there.0, 3);
        assert_ne!(there.1, Arc::as_ptr(&here) as usize);
        assert!(matches!(
            run_in_pool(Some(0), || Ok(())),
            Err(CoreError::Threads(0))
        ));
    }
}
