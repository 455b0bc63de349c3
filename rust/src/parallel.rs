//! Thread-count control shared by every parallel core function.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use crate::error::{GanlocError, Result};

/// A resolved thread count: rayon's global pool or a cached pool of a fixed size.
#[derive(Clone)]
pub struct Threads(Option<Arc<rayon::ThreadPool>>);

impl Threads {
    /// `None`: the global pool (all cores, or `RAYON_NUM_THREADS`); `Some(n)`: exactly `n`.
    ///
    /// # Errors
    /// [`GanlocError::Parameter`] when `threads` is `Some(0)` or the pool cannot be built.
    pub fn new(threads: Option<usize>) -> Result<Self> {
        match threads {
            // In a process forked from one that already used rayon's global pool (e.g. a
            // PyTorch DataLoader worker), that pool's threads do not exist: work sent to it
            // would never run. Such a child gets a pool of its own.
            None if forked_after_global_use() => Ok(Self(Some(pool(rayon::current_num_threads())?))),
            None => Ok(Self(None)),
            Some(0) => Err(GanlocError::parameter("threads", "must be at least 1 (or None for all cores), got 0")),
            Some(n) => Ok(Self(Some(pool(n)?))),
        }
    }

    /// Runs `f` (which may use rayon's parallel iterators) on this pool.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match &self.0 {
            None => f(),
            Some(p) => p.install(f),
        }
    }
}

/// Runs `f` on rayon's global pool (`threads = None`, all cores, or `RAYON_NUM_THREADS`)
/// or on a cached pool with exactly `threads` workers.
///
/// # Errors
/// [`GanlocError::Parameter`] when `threads` is `Some(0)` or the pool cannot be built.
pub fn with_threads<R, F>(threads: Option<usize>, f: F) -> Result<R>
where
    R: Send,
    F: FnOnce() -> R + Send,
{
    Ok(Threads::new(threads)?.install(f))
}

/// Whether this process is a fork of the process that first used rayon's global pool.
fn forked_after_global_use() -> bool {
    static FIRST_PID: OnceLock<u32> = OnceLock::new();
    *FIRST_PID.get_or_init(std::process::id) != std::process::id()
}

/// Pools are cached per process id and size: a forked child never reuses its parent's
/// pools, whose threads it does not have.
fn pool(n: usize) -> Result<Arc<rayon::ThreadPool>> {
    type Pools = HashMap<(u32, usize), Arc<rayon::ThreadPool>>;
    static POOLS: OnceLock<Mutex<Pools>> = OnceLock::new();
    let pools = POOLS.get_or_init(|| Mutex::new(HashMap::new()));
    // A poisoned lock only means another thread panicked while inserting; the map is still valid.
    let mut map = pools.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let key = (std::process::id(), n);
    if let Some(p) = map.get(&key) {
        return Ok(Arc::clone(p));
    }
    let p = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|i| format!("ganloc-{i}"))
        .build()
        .map_err(|e| GanlocError::parameter("threads", format!("cannot start {n} threads: {e}")))?;
    let p = Arc::new(p);
    map.insert(key, Arc::clone(&p));
    Ok(p)
}

/// The number of threads `with_threads(threads, ..)` would use.
pub fn effective_threads(threads: Option<usize>) -> usize {
    threads.unwrap_or_else(rayon::current_num_threads)
}
