//! Glue for `rust/src/seqslam.rs` (SeqSLAM) and `rust/src/flow.rs` (network-flow matching).

use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::prelude::*;

use super::{args, run_detached, to_py};
use crate::flow as core_flow;
use crate::seqslam::{self as core, Border, SearchParams, SeqWindow};

/// Images for the difference matrix, in either supported pixel type.
#[derive(FromPyObject)]
enum Images<'py> {
    U8(PyReadonlyArray3<'py, u8>),
    F32(PyReadonlyArray3<'py, f32>),
}

/// See `ganloc.evaluation.seqslam.sad_matrix`.
#[pyfunction]
#[pyo3(signature = (q, db, *, threads=None))]
fn sad_matrix<'py>(
    py: Python<'py>,
    q: Images<'py>,
    db: Images<'py>,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<Bound<'py, numpy::PyArray2<f32>>> {
    let mut out = None;
    match (&q, &db) {
        (Images::U8(a), Images::U8(b)) => {
            let (a, b) = (a.as_array(), b.as_array());
            run_detached(py, |_| {
                out = Some(core::sad_matrix(a, b, threads)?);
                Ok(())
            })?
        }
        (Images::F32(a), Images::F32(b)) => {
            let (a, b) = (a.as_array(), b.as_array());
            run_detached(py, |_| {
                out = Some(core::sad_matrix(a, b, threads)?);
                Ok(())
            })?
        }
        _ => {
            return Err(pyo3::exceptions::PyTypeError::new_err(
                "db: must have the dtype of q (both uint8 or both float32)",
            ))
        }
    }
    Ok(out.unwrap_or_default().into_pyarray(py))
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

type SearchOut<'py> = (
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<u32>>,
);

/// See `ganloc.evaluation.seqslam.seqslam_search`. Returns (best_index, best_start,
/// best_velocity, best_score, ratio, valid, length).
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
) -> PyResult<SearchOut<'py>> {
    let window: SeqWindow = window.parse().map_err(to_py)?;
    let border: Border = border.parse().map_err(to_py)?;
    let p = SearchParams { ds, velocities, window, r_window, border };
    let d = dd.as_array();
    let mut scores = scores.filter(|s| !s.is_none()).map(|s| args::writable_f32(&s, "scores")).transpose()?;
    let sv = scores.as_mut().map(|s| s.as_array_mut());
    let mut out = None;
    run_detached(py, |kg| {
        out = Some(core::search(d, &p, threads, sv, kg)?);
        Ok(())
    })?;
    let r = out.unwrap_or_default();
    Ok((
        r.best_index.into_pyarray(py),
        r.best_start.into_pyarray(py),
        r.best_velocity.into_pyarray(py),
        r.best_score.into_pyarray(py),
        r.ratio.into_pyarray(py),
        r.valid.into_pyarray(py),
        r.length.into_pyarray(py),
    ))
}

type FlowOut<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<bool>>, Bound<'py, PyArray1<f64>>, f64);

/// See `ganloc.evaluation.flow.flow_match`. Returns (index, matched, node_cost, total_cost).
#[pyfunction]
#[pyo3(signature = (cost, *, fan_out, hidden_cost))]
fn flow_match<'py>(
    py: Python<'py>,
    cost: PyReadonlyArray2<'py, f32>,
    #[pyo3(from_py_with = args::fan_out_arg)] fan_out: usize,
    #[pyo3(from_py_with = args::hidden_cost_arg)] hidden_cost: f64,
) -> PyResult<FlowOut<'py>> {
    let c = cost.as_array();
    let mut out = None;
    run_detached(py, |kg| {
        out = Some(core_flow::flow_match(c, fan_out, hidden_cost, kg)?);
        Ok(())
    })?;
    let r = out.unwrap_or_default();
    Ok((r.index.into_pyarray(py), r.matched.into_pyarray(py), r.node_cost.into_pyarray(py), r.total_cost))
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(sad_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(enhance_contrast_inplace, m)?)?;
    m.add_function(wrap_pyfunction!(seqslam_velocities, m)?)?;
    m.add_function(wrap_pyfunction!(seqslam_search, m)?)?;
    m.add_function(wrap_pyfunction!(flow_match, m)?)?;
    Ok(())
}
