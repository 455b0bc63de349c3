//! Glue for the SSIM functions of `rust/src/ssim.rs`.

use numpy::{PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::args::{self, with_view, Floats2, Floats3};
use super::{run_detached, to_py};
use crate::ssim::prepared as core_prepared;
use crate::ssim::{self as core_ssim, Isa, SsimParams, Window};

/// The SSIM options of `score_matrix` and `ssim`, converted once (`args.rs`; ranges are
/// checked by the core when they are used).
#[pyclass(frozen, module = "ganloc._core")]
pub(super) struct SsimOptions(SsimParams);

#[pymethods]
impl SsimOptions {
    #[new]
    #[pyo3(
        signature = (*, window="gaussian".to_owned(), win_size=None, sigma=1.5, data_range=1.0, normalize=true, k1=0.01, k2=0.03),
        text_signature = "(*, window='gaussian', win_size=None, sigma=1.5, data_range=1.0, normalize=True, k1=0.01, k2=0.03)"
    )]
    #[allow(clippy::too_many_arguments)]
    fn new(
        #[pyo3(from_py_with = args::window_arg)] window: String,
        #[pyo3(from_py_with = args::win_size_arg)] win_size: Option<usize>,
        #[pyo3(from_py_with = args::sigma_arg)] sigma: f64,
        #[pyo3(from_py_with = args::data_range_arg)] data_range: f64,
        #[pyo3(from_py_with = args::normalize_arg)] normalize: bool,
        #[pyo3(from_py_with = args::k1_arg)] k1: f64,
        #[pyo3(from_py_with = args::k2_arg)] k2: f64,
    ) -> PyResult<Self> {
        let window: Window = window.parse().map_err(to_py)?;
        Ok(SsimOptions(SsimParams { window, win_size, sigma, data_range, normalize, k1, k2 }))
    }
}

/// See `ganloc.score_matrix`.
#[pyfunction]
#[pyo3(
    signature = (q, db, options, *, out=None, threads=None),
    text_signature = "(q, db, options, *, out=None, threads=None)"
)]
fn score_matrix<'py>(
    py: Python<'py>,
    q: Floats3<'py>,
    db: Floats3<'py>,
    options: PyRef<'py, SsimOptions>,
    out: Option<Bound<'py, PyAny>>,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
    let p = &options.0;
    let shape = || Ok((with_view!(&q, |v| v.dim().0), with_view!(&db, |v| v.dim().0)));
    args::fill_out(py, out, "out", "float32", shape, |out| {
        with_view!(&q, |qv| with_view!(&db, |dv| run_detached(py, |kg| {
            core_ssim::score_matrix_into(qv, dv, p, threads, out, kg)
        })))
    })
}

/// See `ganloc.ssim`.
#[pyfunction]
#[pyo3(
    signature = (a, b, options),
    text_signature = "(a, b, options)"
)]
fn ssim(py: Python<'_>, a: Floats2<'_>, b: Floats2<'_>, options: PyRef<'_, SsimOptions>) -> PyResult<f64> {
    let p = &options.0;
    with_view!(&a, |av| with_view!(&b, |bv| py.detach(|| core_ssim::ssim_f64(av, bv, p)))).map_err(to_py)
}

/// See `ganloc.prepare_database`.
#[pyfunction]
#[pyo3(
    signature = (db, options, *, out=None, threads=None),
    text_signature = "(db, options, *, out=None, threads=None)"
)]
fn prepare_database<'py>(
    py: Python<'py>,
    db: Floats3<'py>,
    options: PyRef<'py, SsimOptions>,
    out: Option<Bound<'py, PyAny>>,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<Option<Bound<'py, PyArray2<u32>>>> {
    let p = &options.0;
    let (nd, h, w) = with_view!(&db, |v| v.dim());
    let shape = || Ok((nd, core_prepared::prepared_len(h, w, p).map_err(to_py)?));
    args::fill_out(py, out, "out", "uint32", shape, |out| {
        with_view!(&db, |dv| run_detached(py, |kg| core_prepared::prepare_database_into(dv, p, threads, out, kg)))
    })
}

/// `rows` as database indices (each checked non-negative; the core checks the upper bound).
fn row_indices(rows: Option<PyReadonlyArray1<'_, i64>>) -> PyResult<Option<Vec<usize>>> {
    let Some(rows) = rows else { return Ok(None) };
    rows.as_array()
        .iter()
        .map(|&r| {
            usize::try_from(r).map_err(|_| to_py(crate::GanlocError::shape("rows", format!("index {r} is negative"))))
        })
        .collect::<PyResult<Vec<usize>>>()
        .map(Some)
}

/// See `ganloc.score_prepared`.
#[pyfunction]
#[pyo3(
    signature = (q, db, options, *, rows=None, out=None, threads=None),
    text_signature = "(q, db, options, *, rows=None, out=None, threads=None)"
)]
#[allow(clippy::too_many_arguments)]
fn score_prepared<'py>(
    py: Python<'py>,
    q: Floats3<'py>,
    db: PyReadonlyArray2<'py, u32>,
    options: PyRef<'py, SsimOptions>,
    rows: Option<PyReadonlyArray1<'py, i64>>,
    out: Option<Bound<'py, PyAny>>,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
    let p = &options.0;
    let rows = row_indices(rows)?;
    let dv = db.as_array();
    let shape = || Ok((with_view!(&q, |v| v.dim().0), rows.as_ref().map_or(dv.dim().0, Vec::len)));
    args::fill_out(py, out, "out", "float32", shape, |out| {
        with_view!(&q, |qv| run_detached(py, |kg| {
            core_prepared::score_prepared_into(qv, dv, rows.as_deref(), p, threads, out, kg)
        }))
    })
}

/// The SIMD kernel the score matrix uses on this CPU ("avx512", "avx2" or "portable").
#[pyfunction]
fn simd_kernel() -> &'static str {
    Isa::detect().name()
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<SsimOptions>()?;
    m.add_function(wrap_pyfunction!(score_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(ssim, m)?)?;
    m.add_function(wrap_pyfunction!(prepare_database, m)?)?;
    m.add_function(wrap_pyfunction!(score_prepared, m)?)?;
    m.add_function(wrap_pyfunction!(simd_kernel, m)?)?;
    Ok(())
}
