//! Glue for the SSIM functions of `rust/src/ssim.rs`.

use numpy::{IntoPyArray, PyArray2, PyReadonlyArray2, PyReadonlyArray3, PyReadwriteArray2};
use pyo3::prelude::*;

use super::{run_detached, to_py};
use crate::ssim::{self as core_ssim, Isa, SsimParams, Window};

/// A stack of maps in either float dtype.
#[derive(FromPyObject)]
enum Maps3<'py> {
    F32(PyReadonlyArray3<'py, f32>),
    F64(PyReadonlyArray3<'py, f64>),
}

/// One map in either float dtype.
#[derive(FromPyObject)]
enum Map2<'py> {
    F32(PyReadonlyArray2<'py, f32>),
    F64(PyReadonlyArray2<'py, f64>),
}

#[allow(clippy::too_many_arguments)]
fn params(
    window: &str,
    win_size: Option<usize>,
    sigma: f64,
    data_range: f64,
    normalize: bool,
    k1: f64,
    k2: f64,
) -> PyResult<SsimParams> {
    let window: Window = window.parse().map_err(to_py)?;
    Ok(SsimParams { window, win_size, sigma, data_range, normalize, k1, k2 })
}

macro_rules! with_maps {
    ($m:expr, |$v:ident| $body:expr) => {
        match $m {
            Maps3::F32(a) => {
                let $v = a.as_array();
                $body
            }
            Maps3::F64(a) => {
                let $v = a.as_array();
                $body
            }
        }
    };
}

/// See `ganloc.score_matrix`.
#[pyfunction]
#[pyo3(signature = (q, db, *, window="gaussian", win_size=None, sigma=1.5, data_range=1.0, normalize=true, k1=0.01, k2=0.03, out=None, threads=None))]
#[allow(clippy::too_many_arguments)]
fn score_matrix<'py>(
    py: Python<'py>,
    q: Maps3<'py>,
    db: Maps3<'py>,
    window: &str,
    win_size: Option<usize>,
    sigma: f64,
    data_range: f64,
    normalize: bool,
    k1: f64,
    k2: f64,
    out: Option<PyReadwriteArray2<'py, f32>>,
    threads: Option<usize>,
) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
    let p = params(window, win_size, sigma, data_range, normalize, k1, k2)?;
    match out {
        Some(mut out) => {
            let o = out.as_array_mut();
            with_maps!(&q, |qv| with_maps!(&db, |dv| run_detached(py, |kg| core_ssim::score_matrix_into(
                qv, dv, &p, threads, o, kg
            ))))?;
            Ok(None)
        }
        None => {
            let (nq, nd) = (with_maps!(&q, |v| v.dim().0), with_maps!(&db, |v| v.dim().0));
            let mut res = ndarray::Array2::<f32>::zeros((nq, nd));
            let o = res.view_mut();
            with_maps!(&q, |qv| with_maps!(&db, |dv| run_detached(py, |kg| core_ssim::score_matrix_into(
                qv, dv, &p, threads, o, kg
            ))))?;
            Ok(Some(res.into_pyarray(py)))
        }
    }
}

/// See `ganloc.ssim`.
#[pyfunction]
#[pyo3(signature = (a, b, *, window="gaussian", win_size=None, sigma=1.5, data_range=1.0, normalize=true, k1=0.01, k2=0.03))]
#[allow(clippy::too_many_arguments)]
fn ssim(
    py: Python<'_>,
    a: Map2<'_>,
    b: Map2<'_>,
    window: &str,
    win_size: Option<usize>,
    sigma: f64,
    data_range: f64,
    normalize: bool,
    k1: f64,
    k2: f64,
) -> PyResult<f64> {
    let p = params(window, win_size, sigma, data_range, normalize, k1, k2)?;
    let r = match (&a, &b) {
        (Map2::F32(a), Map2::F32(b)) => {
            let (a, b) = (a.as_array(), b.as_array());
            py.detach(|| core_ssim::ssim_f64(a, b, &p))
        }
        (Map2::F32(a), Map2::F64(b)) => {
            let (a, b) = (a.as_array(), b.as_array());
            py.detach(|| core_ssim::ssim_f64(a, b, &p))
        }
        (Map2::F64(a), Map2::F32(b)) => {
            let (a, b) = (a.as_array(), b.as_array());
            py.detach(|| core_ssim::ssim_f64(a, b, &p))
        }
        (Map2::F64(a), Map2::F64(b)) => {
            let (a, b) = (a.as_array(), b.as_array());
            py.detach(|| core_ssim::ssim_f64(a, b, &p))
        }
    };
    r.map_err(to_py)
}

/// The SIMD kernel the score matrix uses on this CPU ("avx512", "avx2" or "portable").
#[pyfunction]
fn simd_kernel() -> &'static str {
    Isa::detect().name()
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(score_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(ssim, m)?)?;
    m.add_function(wrap_pyfunction!(simd_kernel, m)?)?;
    Ok(())
}
