//! pyo3 glue for `ganloc._core`: argument conversion, GIL release, error mapping. No logic.
//!
//! One submodule per core module (`python/ssim.rs`, ...), each with a `register` function.

use std::sync::atomic::AtomicBool;

use pyo3::exceptions::{PyKeyboardInterrupt, PyValueError};
use pyo3::prelude::*;

use crate::error::GanlocError;
use crate::parallel::Threads;

mod args;
mod flow;
mod pr;
mod seqslam;
mod ssim;

pyo3::create_exception!(_core, GanlocValueError, PyValueError, "Base class of ganloc's ValueErrors.");
pyo3::create_exception!(_core, ShapeError, GanlocValueError, "Array shapes that do not fit the operation.");
pyo3::create_exception!(_core, ParameterError, GanlocValueError, "A parameter outside its allowed range.");
pyo3::create_exception!(_core, NonFiniteError, GanlocValueError, "NaN or infinite values in an input array.");

/// Maps a core error to its typed Python exception.
pub(crate) fn to_py(e: GanlocError) -> PyErr {
    let msg = e.to_string();
    match e {
        GanlocError::Shape { .. } => ShapeError::new_err(msg),
        GanlocError::Parameter { .. } => ParameterError::new_err(msg),
        GanlocError::NonFinite { .. } => NonFiniteError::new_err(msg),
        GanlocError::Interrupted => PyKeyboardInterrupt::new_err(msg),
    }
}

/// Runs a core computation with the GIL released and returns its result. `f` gets a
/// `keep_going` callback that checks for Ctrl-C (Python's signal handlers; it must be called
/// on the calling thread); when it says stop, the computation returns
/// `GanlocError::Interrupted` and the pending `KeyboardInterrupt` is raised.
pub(crate) fn run_detached<R, F>(py: Python<'_>, f: F) -> PyResult<R>
where
    R: Send,
    F: FnOnce(&mut dyn FnMut() -> bool) -> crate::Result<R> + Send,
{
    let mut pending: Option<PyErr> = None;
    let res = py.detach(|| {
        let mut keep_going = || match Python::attach(|py| py.check_signals()) {
            Ok(()) => true,
            Err(e) => {
                pending = Some(e);
                false
            }
        };
        f(&mut keep_going)
    });
    match (res, pending) {
        (Err(GanlocError::Interrupted), Some(e)) => Err(e),
        (r, _) => r.map_err(to_py),
    }
}

/// [`run_detached`] for a core computation that runs on the caller's pool and checks a stop
/// flag (the PR sweeps): `f(stop)` runs on `pool` ([`Threads::install_polled`]) while this
/// thread polls for Ctrl-C.
pub(crate) fn run_polled<R, F>(py: Python<'_>, pool: &Threads, f: F) -> PyResult<R>
where
    R: Send,
    F: FnOnce(&AtomicBool) -> crate::Result<R> + Send,
{
    run_detached(py, |keep_going| pool.install_polled(keep_going, f)?)
}

/// The number of threads `threads=None` uses.
#[pyfunction]
fn default_threads() -> usize {
    crate::parallel::effective_threads(None)
}

#[pymodule(gil_used = false)]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("__version__", crate::VERSION.replace("-alpha", "a").replace("-beta", "b"))?;
    m.add("GanlocValueError", py.get_type::<GanlocValueError>())?;
    m.add("ShapeError", py.get_type::<ShapeError>())?;
    m.add("ParameterError", py.get_type::<ParameterError>())?;
    m.add("NonFiniteError", py.get_type::<NonFiniteError>())?;
    m.add_function(wrap_pyfunction!(default_threads, m)?)?;
    ssim::register(m)?;
    pr::register(m)?;
    seqslam::register(m)?;
    flow::register(m)?;
    Ok(())
}
