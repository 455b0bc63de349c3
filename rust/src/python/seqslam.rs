//! Glue for `rust/src/seqslam.rs` (SeqSLAM).

use numpy::ndarray::Ix3;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::args::{self, EitherArray};
use super::{run_detached, to_py};
use crate::seqslam::{self as core, Border, SearchParams, SeqWindow};

/// Images for the difference matrix: uint8 (`T1`) or float32 (`T2`).
type Images<'py> = EitherArray<'py, u8, f32, Ix3>;

/// See `ganloc.evaluation.seqslam.sad_matrix`.
#[pyfunction]
#[pyo3(signature = (q, db, *, threads=None))]
fn sad_matrix<'py>(
    py: Python<'py>,
    q: Images<'py>,
    db: Images<'py>,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<Bound<'py, numpy::PyArray2<f32>>> {
    let out = match (&q, &db) {
        (EitherArray::T1(a), EitherArray::T1(b)) => {
            let (a, b) = (a.as_array(), b.as_array());
            run_detached(py, |_| core::sad_matrix(a, b, threads))?
        }
        (EitherArray::T2(a), EitherArray::T2(b)) => {
            let (a, b) = (a.as_array(), b.as_array());
            run_detached(py, |_| core::sad_matrix(a, b, threads))?
        }
        _ => {
            return Err(pyo3::exceptions::PyTypeError::new_err(
                "db: must have the dtype of q (both uint8 or both float32)",
            ))
        }
    };
    Ok(out.into_pyarray(py))
}

/// See `ganloc.evaluation.seqslam.enhance_contrast` (this one works in place).
#[pyfunction]
#[pyo3(signature = (diff, r, *, threads=None))]
fn enhance_contrast_inplace(
    py: Python<'_>,
    diff: Bound<'_, PyAny>,
    #[pyo3(from_py_with = args::r_arg)] r: usize,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<()> {
    let mut diff = args::writable_f32(&diff, "diff")?;
    let d = diff.as_array_mut();
    run_detached(py, |_| core::enhance_contrast(d, r, threads))
}

/// See `ganloc.evaluation.seqslam.seqslam_velocities`.
#[pyfunction]
#[pyo3(signature = (ds, vmin, vmax, v_step=None))]
fn seqslam_velocities(
    #[pyo3(from_py_with = args::ds_arg)] ds: usize,
    #[pyo3(from_py_with = args::vmin_arg)] vmin: f64,
    #[pyo3(from_py_with = args::vmax_arg)] vmax: f64,
    #[pyo3(from_py_with = args::v_step_arg)] v_step: Option<f64>,
) -> PyResult<Vec<f64>> {
    core::velocities(ds, vmin, vmax, v_step).map_err(to_py)
}

/// What the trajectory search found per query (`seqslam::SearchResult`).
#[pyclass(frozen, get_all, module = "ganloc._core")]
pub(super) struct SeqSearch {
    best_index: Py<PyArray1<i64>>,
    best_start: Py<PyArray1<i64>>,
    best_velocity: Py<PyArray1<i64>>,
    best_score: Py<PyArray1<f32>>,
    ratio: Py<PyArray1<f32>>,
    valid: Py<PyArray1<bool>>,
    length: Py<PyArray1<u32>>,
}

/// See `ganloc.evaluation.seqslam.seqslam_search`.
#[pyfunction]
#[pyo3(
    signature = (dd, *, ds, velocities, window="centred".to_owned(), r_window=10, border="truncate".to_owned(), scores=None, threads=None),
    text_signature = "(dd, *, ds, velocities, window='centred', r_window=10, border='truncate', scores=None, threads=None)"
)]
#[allow(clippy::too_many_arguments)]
fn seqslam_search<'py>(
    py: Python<'py>,
    dd: PyReadonlyArray2<'py, f32>,
    #[pyo3(from_py_with = args::ds_arg)] ds: usize,
    velocities: Vec<f64>,
    #[pyo3(from_py_with = args::window_arg)] window: String,
    #[pyo3(from_py_with = args::r_window_arg)] r_window: usize,
    #[pyo3(from_py_with = args::border_arg)] border: String,
    scores: Option<Bound<'py, PyAny>>,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<SeqSearch> {
    let window: SeqWindow = window.parse().map_err(to_py)?;
    let border: Border = border.parse().map_err(to_py)?;
    let p = SearchParams { ds, velocities, window, r_window, border };
    let d = dd.as_array();
    let mut scores = scores.filter(|s| !s.is_none()).map(|s| args::writable_f32(&s, "scores")).transpose()?;
    let sv = scores.as_mut().map(|s| s.as_array_mut());
    let r = run_detached(py, |kg| core::search(d, &p, threads, sv, kg))?;
    Ok(SeqSearch {
        best_index: r.best_index.into_pyarray(py).unbind(),
        best_start: r.best_start.into_pyarray(py).unbind(),
        best_velocity: r.best_velocity.into_pyarray(py).unbind(),
        best_score: r.best_score.into_pyarray(py).unbind(),
        ratio: r.ratio.into_pyarray(py).unbind(),
        valid: r.valid.into_pyarray(py).unbind(),
        length: r.length.into_pyarray(py).unbind(),
    })
}

/// What the one-frame causal search found for the newest frame (`seqslam::SearchLast`).
#[pyclass(frozen, get_all, module = "ganloc._core")]
pub(super) struct SeqStep {
    best_index: i64,
    best_start: i64,
    best_velocity: i64,
    best_score: f32,
    ratio: f32,
    valid: bool,
    length: u32,
    scores: Option<Py<PyArray1<f32>>>,
}

/// See `ganloc.evaluation.seqslam.seqslam_search_last`.
#[pyfunction]
#[pyo3(
    signature = (window, *, ds, velocities, r_window=10, return_scores=false, threads=None),
    text_signature = "(window, *, ds, velocities, r_window=10, return_scores=False, threads=None)"
)]
fn seqslam_search_last<'py>(
    py: Python<'py>,
    window: PyReadonlyArray2<'py, f32>,
    #[pyo3(from_py_with = args::ds_arg)] ds: usize,
    velocities: Vec<f64>,
    #[pyo3(from_py_with = args::r_window_arg)] r_window: usize,
    #[pyo3(from_py_with = args::return_scores_arg)] return_scores: bool,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<SeqStep> {
    let w = window.as_array();
    let r = run_detached(py, |_| core::search_last(w, ds, &velocities, r_window, threads, return_scores))?;
    Ok(SeqStep {
        best_index: r.best_index,
        best_start: r.best_start,
        best_velocity: r.best_velocity,
        best_score: r.best_score,
        ratio: r.ratio,
        valid: r.valid,
        length: r.length,
        scores: r.scores.map(|s| s.into_pyarray(py).unbind()),
    })
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(sad_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(enhance_contrast_inplace, m)?)?;
    m.add_function(wrap_pyfunction!(seqslam_velocities, m)?)?;
    m.add_function(wrap_pyfunction!(seqslam_search, m)?)?;
    m.add_function(wrap_pyfunction!(seqslam_search_last, m)?)?;
    m.add_class::<SeqSearch>()?;
    m.add_class::<SeqStep>()?;
    Ok(())
}
