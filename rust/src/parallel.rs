//! Thread-count control shared by every parallel core function.
//!
//! The one rule for `threads` lives here ([`Threads::new`], [`threads_error`]): `None` means
//! rayon's global pool (all cores, or `RAYON_NUM_THREADS`), `Some(n)` needs
//! `1 ≤ n ≤` [`max_threads`]. A count equal to the global pool's size reuses that pool; other
//! counts get a pool of their own, and at most [`POOL_CACHE`] of those are kept (the least
//! recently used one is dropped, and its threads exit), so a program that tries many thread
//! counts does not pile up OS threads.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use crate::error::{GanlocError, Result};

/// Pools of explicit sizes kept alive for reuse.
pub const POOL_CACHE: usize = 4;

/// Worker threads per core accepted at most.
pub const THREADS_PER_CORE: usize = 4;

/// The largest accepted `threads`: [`THREADS_PER_CORE`] × the cores of this machine, and at
/// least 8 (so that small machines can still test thread-count independence).
pub fn max_threads() -> usize {
    (THREADS_PER_CORE * cores()).max(8)
}

/// The cores of this machine, asked once: `available_parallelism` reads the cgroup quota
/// files on Linux (about 10 µs), too slow for functions called once per video frame.
fn cores() -> usize {
    static CORES: OnceLock<usize> = OnceLock::new();
    *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get))
}

/// The error for a `threads` value outside the allowed range; `got` is the value as given
/// (the Python glue passes integers that do not even fit a `usize` here too).
pub fn threads_error(got: &dyn std::fmt::Display) -> GanlocError {
    GanlocError::parameter(
        "threads",
        format!(
            "must be an integer in 1..={} ({THREADS_PER_CORE} x the {} cores, at least 8) or None for all cores, got {got}",
            max_threads(),
            cores()
        ),
    )
}

/// A resolved thread count: rayon's global pool or a cached pool of a fixed size.
#[derive(Clone)]
pub struct Threads(Option<Arc<rayon::ThreadPool>>);

impl Threads {
    /// `None`: the global pool (all cores, or `RAYON_NUM_THREADS`); `Some(n)`: exactly `n`.
    ///
    /// # Errors
    /// [`GanlocError::Parameter`] when `threads` is `Some(0)`, above [`max_threads`], or the
    /// pool cannot be built.
    pub fn new(threads: Option<usize>) -> Result<Self> {
        match threads {
            Some(n) if n == 0 || n > max_threads() => Err(threads_error(&n)),
            // In a process forked from one that already used rayon's global pool (e.g. a
            // PyTorch DataLoader worker), that pool's threads do not exist: work sent to it
            // would never run. Such a child gets a pool of its own.
            None if forked_after_global_use() => Ok(Self(Some(pool(rayon::current_num_threads())?))),
            None => Ok(Self(None)),
            Some(n) if n == global_size() && !forked_after_global_use() => Ok(Self(None)),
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

    /// The number of worker threads.
    pub fn len(&self) -> usize {
        match &self.0 {
            None => global_size(),
            Some(p) => p.current_num_threads(),
        }
    }

    /// Always `false` (a pool has at least one thread); for clippy's `len_without_is_empty`.
    pub fn is_empty(&self) -> bool {
        false
    }
}

/// How often [`Threads::install_polled`] asks whether to keep going.
pub const POLL_INTERVAL: Duration = Duration::from_millis(20);

impl Threads {
    /// Runs `f(stop)` on this pool while the calling thread calls `keep_going` every
    /// [`POLL_INTERVAL`] (and once more when `f` is done). When `keep_going` returns `false`,
    /// `stop` is set; `f` should check it often (every few milliseconds of work) and return
    /// early, and the call then returns [`GanlocError::Interrupted`].
    ///
    /// The calling thread only waits and polls (it need not be a worker), so `keep_going`
    /// may do things only that thread can, such as checking Python's signals.
    ///
    /// # Errors
    /// [`GanlocError::Interrupted`] when `keep_going` returned `false`.
    pub fn install_polled<R: Send>(
        &self,
        keep_going: &mut dyn FnMut() -> bool,
        f: impl FnOnce(&AtomicBool) -> R + Send,
    ) -> Result<R> {
        let stop = AtomicBool::new(false);
        let done = AtomicBool::new(false);
        let mut out = None;
        let caller = std::thread::current();
        // The same scope body for the global pool and an own pool (a macro, so that the
        // closure's scope lifetime is inferred at each use).
        macro_rules! body {
            () => {
                |s| {
                    let (out, stop, done) = (&mut out, &stop, &done);
                    s.spawn(move |_| {
                        *out = Some(f(stop));
                        done.store(true, Ordering::Release);
                        caller.unpark();
                    });
                    while !done.load(Ordering::Acquire) {
                        std::thread::park_timeout(POLL_INTERVAL);
                        if !done.load(Ordering::Acquire) && !stop.load(Ordering::Relaxed) && !keep_going() {
                            stop.store(true, Ordering::Relaxed);
                        }
                    }
                }
            };
        }
        match &self.0 {
            None => rayon::in_place_scope(body!()),
            Some(p) => p.in_place_scope(body!()),
        }
        if stop.load(Ordering::Relaxed) || !keep_going() {
            return Err(GanlocError::Interrupted);
        }
        out.ok_or(GanlocError::Interrupted)
    }
}

/// `Err(`[`GanlocError::Interrupted`]`)` once `stop` is set: the check that work run by
/// [`Threads::install_polled`] makes between its pieces (chunks, rows, stages).
///
/// # Errors
/// [`GanlocError::Interrupted`] when `stop` is set.
#[inline]
pub fn stopped(stop: &AtomicBool) -> Result<()> {
    if stop.load(Ordering::Relaxed) {
        Err(GanlocError::Interrupted)
    } else {
        Ok(())
    }
}

/// Runs `f` on rayon's global pool (`threads = None`, all cores, or `RAYON_NUM_THREADS`)
/// or on a cached pool with exactly `threads` workers.
///
/// # Errors
/// As [`Threads::new`].
pub fn with_threads<R, F>(threads: Option<usize>, f: F) -> Result<R>
where
    R: Send,
    F: FnOnce() -> R + Send,
{
    Ok(Threads::new(threads)?.install(f))
}

/// The size of rayon's global pool (all cores, or `RAYON_NUM_THREADS`).
fn global_size() -> usize {
    static SIZE: OnceLock<usize> = OnceLock::new();
    *SIZE.get_or_init(|| {
        if rayon::current_thread_index().is_none() {
            rayon::current_num_threads()
        } else {
            // Inside a pool's worker `current_num_threads` is that pool's size; a plain
            // thread sees the global pool's.
            std::thread::scope(|s| s.spawn(rayon::current_num_threads).join().unwrap_or(1))
        }
    })
}

/// Whether this process is a fork of the process that first used rayon's global pool.
fn forked_after_global_use() -> bool {
    static FIRST_PID: OnceLock<u32> = OnceLock::new();
    *FIRST_PID.get_or_init(std::process::id) != std::process::id()
}

/// The cached pools, most recently used last, keyed by process id and size.
type Pools = Vec<((u32, usize), Arc<rayon::ThreadPool>)>;

fn pools() -> &'static Mutex<Pools> {
    static POOLS: OnceLock<Mutex<Pools>> = OnceLock::new();
    POOLS.get_or_init(|| Mutex::new(Vec::new()))
}

/// A pool of `n` workers, from the cache or new. Pools are keyed per process id: a forked
/// child never reuses its parent's pools, whose threads it does not have.
fn pool(n: usize) -> Result<Arc<rayon::ThreadPool>> {
    // A poisoned lock only means another thread panicked while updating; the list is valid.
    let mut list = pools().lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let pid = std::process::id();
    // A forked child's copies of its parent's pools have no threads behind them: forget them
    // (dropping one would signal threads that do not exist, through locks copied mid-use).
    let (mine, inherited): (Pools, Pools) = std::mem::take(&mut *list).into_iter().partition(|(k, _)| k.0 == pid);
    std::mem::forget(inherited);
    *list = mine;
    if let Some(i) = list.iter().position(|(k, _)| *k == (pid, n)) {
        let entry = list.remove(i);
        let p = Arc::clone(&entry.1);
        list.push(entry);
        return Ok(p);
    }
    let p = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|i| format!("ganloc-{i}"))
        .build()
        .map_err(|e| GanlocError::parameter("threads", format!("cannot start {n} threads: {e}")))?;
    let p = Arc::new(p);
    if list.len() >= POOL_CACHE {
        // Dropped here unless a running call still holds it; its threads then exit.
        list.remove(0);
    }
    list.push(((pid, n), Arc::clone(&p)));
    Ok(p)
}

/// The number of threads `with_threads(threads, ..)` would use.
pub fn effective_threads(threads: Option<usize>) -> usize {
    threads.unwrap_or_else(global_size)
}

/// The number of explicit-size pools currently cached (tests).
pub fn cached_pools() -> usize {
    let pid = std::process::id();
    pools().lock().unwrap_or_else(std::sync::PoisonError::into_inner).iter().filter(|(k, _)| k.0 == pid).count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threads_are_bounded_and_pools_are_few() {
        assert!(matches!(Threads::new(Some(0)), Err(GanlocError::Parameter { arg: "threads", .. })));
        let e = Threads::new(Some(max_threads() + 1)).err().expect("too many");
        assert!(e.to_string().contains(&format!("1..={}", max_threads())), "{e}");
        assert!(Threads::new(Some(usize::MAX)).is_err());
        for n in 1..=max_threads().min(12) {
            let t = Threads::new(Some(n)).expect("valid");
            assert_eq!(t.install(rayon::current_num_threads), n);
            assert_eq!(t.len(), n);
            assert!(cached_pools() <= POOL_CACHE);
        }
        // The global pool's size reuses the global pool.
        let g = Threads::new(Some(global_size())).expect("valid");
        assert!(g.0.is_none());
        assert_eq!(effective_threads(None), global_size());
    }

    #[test]
    fn polled_install_stops_long_work_soon() {
        let t = Threads::new(Some(2)).expect("valid");
        let mut polls = 0;
        let start = std::time::Instant::now();
        let r = t.install_polled(
            &mut || {
                polls += 1;
                polls < 3
            },
            |stop| {
                // "Work" of up to 20 s that checks `stop` every millisecond.
                for _ in 0..20_000 {
                    if stop.load(Ordering::Relaxed) {
                        return false;
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                true
            },
        );
        assert_eq!(r, Err(GanlocError::Interrupted));
        assert_eq!(polls, 3);
        assert!(start.elapsed() < Duration::from_secs(5), "{:?}", start.elapsed());
        // Short work: one final poll, the result comes back.
        let mut n = 0;
        assert_eq!(
            t.install_polled(
                &mut || {
                    n += 1;
                    true
                },
                |_| rayon::current_num_threads()
            ),
            Ok(2)
        );
        assert!(n >= 1);
    }
}
