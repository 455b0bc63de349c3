//! Glue for the place-recognition metrics of `rust/src/pr.rs`. The public API is
//! `ganloc.evaluation.metrics`; these functions take already-checked arrays. Every sweep runs
//! through [`run_polled`], so Ctrl-C stops it.

use numpy::ndarray::Ix1;
use numpy::{IntoPyArray, PyArray1, PyArrayMethods, PyReadonlyArray1};
use pyo3::prelude::*;

use super::args::{self, with_view, EitherArray, Floats1, Floats2};
use super::{run_detached, run_polled, to_py};
use crate::error::GanlocError;
use crate::parallel::Threads;
use crate::pr::{self, PrCurve};

/// Predicted database indices: int64, or uint64 (whose values beyond `i64` are errors, not
/// wrapped to "no match").
type Indices<'py> = EitherArray<'py, i64, u64, Ix1>;

fn indices_i64(b: &Indices<'_>, n_db: usize) -> crate::Result<Vec<i64>> {
    match b {
        EitherArray::T1(a) => Ok(a.as_array().to_vec()),
        EitherArray::T2(a) => a
            .as_array()
            .iter()
            .enumerate()
            .map(|(q, &b)| i64::try_from(b).map_err(|_| pr::index_error(q, &b, n_db)))
            .collect(),
    }
}

/// Sparse hard and soft ground truth as the core takes it (`pr::GroundTruth`): the CSR
/// arrays of `ganloc.evaluation.metrics.GroundTruth`, int64. The patterns are checked where
/// they are used, by `pr::GroundTruth::new`.
#[pyclass(frozen, module = "ganloc._core")]
pub(super) struct GroundTruth {
    n_queries: usize,
    n_db: usize,
    hard_indptr: Py<PyArray1<i64>>,
    hard_indices: Py<PyArray1<i64>>,
    soft_indptr: Py<PyArray1<i64>>,
    soft_indices: Py<PyArray1<i64>>,
}

#[pymethods]
impl GroundTruth {
    #[new]
    #[pyo3(signature = (n_queries, n_db, hard_indptr, hard_indices, soft_indptr, soft_indices))]
    fn new(
        n_queries: usize,
        n_db: usize,
        hard_indptr: PyReadonlyArray1<'_, i64>,
        hard_indices: PyReadonlyArray1<'_, i64>,
        soft_indptr: PyReadonlyArray1<'_, i64>,
        soft_indices: PyReadonlyArray1<'_, i64>,
    ) -> Self {
        let own = |a: PyReadonlyArray1<'_, i64>| a.as_unbound().clone_ref(a.py());
        GroundTruth {
            n_queries,
            n_db,
            hard_indptr: own(hard_indptr),
            hard_indices: own(hard_indices),
            soft_indptr: own(soft_indptr),
            soft_indices: own(soft_indices),
        }
    }
}

/// The four CSR arrays of a [`GroundTruth`], borrowed read-only for one call.
struct GtArrays<'py> {
    n_queries: usize,
    n_db: usize,
    arrays: [PyReadonlyArray1<'py, i64>; 4],
}

impl<'py> GtArrays<'py> {
    fn borrow(py: Python<'py>, g: &GroundTruth) -> PyResult<Self> {
        let r = |a: &Py<PyArray1<i64>>| a.bind(py).try_readonly().map_err(PyErr::from);
        Ok(GtArrays {
            n_queries: g.n_queries,
            n_db: g.n_db,
            arrays: [r(&g.hard_indptr)?, r(&g.hard_indices)?, r(&g.soft_indptr)?, r(&g.soft_indices)?],
        })
    }

    /// The checked core view.
    fn view(&self) -> PyResult<pr::GroundTruth<'_>> {
        fn slice<'a>(a: &'a PyReadonlyArray1<'_, i64>) -> PyResult<&'a [i64]> {
            a.as_slice().map_err(|_| to_py(GanlocError::shape("gt", "CSR arrays must be contiguous int64")))
        }
        let [hp, hi, sp, si] = &self.arrays;
        pr::GroundTruth::new(self.n_queries, self.n_db, slice(hp)?, slice(hi)?, slice(sp)?, slice(si)?).map_err(to_py)
    }
}

/// A precision–recall curve as the core computed it (`pr::PrCurve`), in scikit-learn's layout.
/// `tp` and `fp` are empty when the sweep did not store them (see `pr_counts`).
#[pyclass(frozen, get_all, module = "ganloc._core")]
pub(super) struct Curve {
    precision: Py<PyArray1<f64>>,
    recall: Py<PyArray1<f64>>,
    thresholds: Py<PyArray1<f64>>,
    tp: Py<PyArray1<i64>>,
    fp: Py<PyArray1<i64>>,
    n_relevant: u64,
    fp_tail: Py<PyArray1<i64>>,
    /// For binned sweeps, the largest recall step the bins can hide.
    max_recall_gap: Option<f64>,
    /// For one-match-per-query curves: per query 1 correct, 0 wrong, −1 no prediction, −2 ignored.
    outcome: Option<Py<PyArray1<i8>>>,
}

fn to_i64(v: Vec<u64>) -> Vec<i64> {
    v.into_iter().map(|x| x as i64).collect()
}

fn curve_to_py(py: Python<'_>, c: PrCurve, max_recall_gap: Option<f64>, outcome: Option<Vec<i8>>) -> Curve {
    Curve {
        precision: c.precision.into_pyarray(py).unbind(),
        recall: c.recall.into_pyarray(py).unbind(),
        thresholds: c.thresholds.into_pyarray(py).unbind(),
        tp: to_i64(c.tp).into_pyarray(py).unbind(),
        fp: to_i64(c.fp).into_pyarray(py).unbind(),
        n_relevant: c.n_relevant,
        fp_tail: to_i64(c.fp_tail).into_pyarray(py).unbind(),
        max_recall_gap,
        outcome: outcome.map(|o| o.into_pyarray(py).unbind()),
    }
}

/// Best match, its score and the rank of the best hard match per query row (`pr::RowScan`).
#[pyclass(frozen, get_all, module = "ganloc._core")]
pub(super) struct RowScan {
    best_index: Py<PyArray1<i64>>,
    best_score: Py<PyArray1<f64>>,
    rank: Py<PyArray1<i64>>,
}

type Counts<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>);

/// Exact `(tp, fp)` of a curve whose sweep did not store them (`PrCurve::counts`).
#[pyfunction]
fn pr_counts<'py>(
    py: Python<'py>,
    precision: PyReadonlyArray1<'py, f64>,
    recall: PyReadonlyArray1<'py, f64>,
    n_thresholds: usize,
    n_relevant: u64,
    fp_tail: PyReadonlyArray1<'py, i64>,
) -> PyResult<Counts<'py>> {
    let c = PrCurve {
        precision: precision.as_array().to_vec(),
        recall: recall.as_array().to_vec(),
        thresholds: vec![0.0; n_thresholds],
        tp: Vec::new(),
        fp: Vec::new(),
        fp_tail: fp_tail.as_array().iter().map(|&x| x.max(0) as u64).collect(),
        n_relevant,
    };
    let (tp, fp) = run_detached(py, |_| c.counts())?;
    Ok((to_i64(tp).into_pyarray(py), to_i64(fp).into_pyarray(py)))
}

/// Best match, its score and the rank of the best hard match per query row.
#[pyfunction]
#[pyo3(signature = (scores, gt=None, *, higher_is_better=true, threads=None))]
fn pr_scan_rows<'py>(
    py: Python<'py>,
    scores: Floats2<'py>,
    gt: Option<PyRef<'py, GroundTruth>>,
    #[pyo3(from_py_with = args::higher_is_better_arg)] higher_is_better: bool,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<RowScan> {
    let t = Threads::new(threads).map_err(to_py)?;
    let arrays = gt.map(|g| GtArrays::borrow(py, &g)).transpose()?;
    let g = arrays.as_ref().map(GtArrays::view).transpose()?;
    let r = with_view!(&scores, |v| run_polled(py, &t, |stop| pr::scan_rows(v, g.as_ref(), higher_is_better, stop)))?;
    Ok(RowScan {
        best_index: r.best_index.into_pyarray(py).unbind(),
        best_score: r.best_score.into_pyarray(py).unbind(),
        rank: r.rank.into_pyarray(py).unbind(),
    })
}

/// The "single" or "vprbench" curve of one predicted match per query, with the per-query
/// outcome (1 correct, 0 wrong, -1 no prediction, -2 ignored).
#[pyfunction]
#[pyo3(
    signature = (best_index, confidence, gt, *, higher_is_better=true, protocol="single".to_owned()),
    text_signature = "(best_index, confidence, gt, *, higher_is_better=True, protocol='single')"
)]
fn pr_matches_curve<'py>(
    py: Python<'py>,
    best_index: Indices<'py>,
    confidence: PyReadonlyArray1<'py, f64>,
    gt: PyRef<'py, GroundTruth>,
    #[pyo3(from_py_with = args::higher_is_better_arg)] higher_is_better: bool,
    #[pyo3(from_py_with = args::protocol_arg)] protocol: String,
) -> PyResult<Curve> {
    let arrays = GtArrays::borrow(py, &gt)?;
    let g = arrays.view()?;
    let b = indices_i64(&best_index, g.n_db).map_err(to_py)?;
    let c = confidence.as_array();
    let vpr = match protocol.as_str() {
        "single" => false,
        "vprbench" => true,
        other => {
            return Err(to_py(GanlocError::parameter(
                "protocol",
                format!("must be 'single' or 'vprbench' here, got {other:?}"),
            )))
        }
    };
    let (curve, outcome) = run_detached(py, |_| -> crate::Result<_> {
        let c = c.to_vec();
        let m = pr::classify_matches(&b, &c, &g, higher_is_better)?;
        let curve = if vpr { m.vprbench_curve(higher_is_better) } else { m.single_curve(higher_is_better) };
        Ok((curve, m.outcome))
    })?;
    Ok(curve_to_py(py, curve, None, Some(outcome)))
}

/// A binned sweep's curve and its `max_recall_gap`.
fn with_gap(b: pr::Binned) -> (PrCurve, Option<f64>) {
    (b.curve, Some(b.max_recall_gap))
}

/// The all-pairs ("multi") curve; with `binned`, also the bound `max_recall_gap`.
#[pyfunction]
#[pyo3(signature = (scores, gt, *, higher_is_better=true, binned=None, threads=None))]
fn pr_multi_curve<'py>(
    py: Python<'py>,
    scores: Floats2<'py>,
    gt: PyRef<'py, GroundTruth>,
    #[pyo3(from_py_with = args::higher_is_better_arg)] higher_is_better: bool,
    #[pyo3(from_py_with = args::binned_arg)] binned: Option<usize>,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<Curve> {
    let t = Threads::new(threads).map_err(to_py)?;
    let arrays = GtArrays::borrow(py, &gt)?;
    let g = arrays.view()?;
    let (c, gap) = with_view!(&scores, |v| run_polled(py, &t, |stop| match binned {
        None => pr::multi_sweep(v, &g, higher_is_better, stop).map(|c| (c, None)),
        Some(nb) => pr::multi_sweep_binned(v, &g, higher_is_better, nb, stop).map(with_gap),
    }))?;
    Ok(curve_to_py(py, c, gap, None))
}

/// The curve of flat `(scores, labels)`, scikit-learn's `precision_recall_curve` input.
#[pyfunction]
#[pyo3(signature = (scores, labels, *, higher_is_better=true, binned=None, threads=None))]
fn pr_binary_curve<'py>(
    py: Python<'py>,
    scores: Floats1<'py>,
    labels: PyReadonlyArray1<'py, bool>,
    #[pyo3(from_py_with = args::higher_is_better_arg)] higher_is_better: bool,
    #[pyo3(from_py_with = args::binned_arg)] binned: Option<usize>,
    #[pyo3(from_py_with = args::threads_arg)] threads: Option<usize>,
) -> PyResult<Curve> {
    let t = Threads::new(threads).map_err(to_py)?;
    let l = labels.as_array();
    let (c, gap) = with_view!(&scores, |v| run_polled(py, &t, |stop| match binned {
        None => pr::binary_sweep(v, l, higher_is_better, stop).map(|c| (c, None)),
        Some(nb) => pr::binary_sweep_binned(v, l, higher_is_better, nb, stop).map(with_gap),
    }))?;
    Ok(curve_to_py(py, c, gap, None))
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(pr_scan_rows, m)?)?;
    m.add_function(wrap_pyfunction!(pr_matches_curve, m)?)?;
    m.add_function(wrap_pyfunction!(pr_multi_curve, m)?)?;
    m.add_function(wrap_pyfunction!(pr_binary_curve, m)?)?;
    m.add_function(wrap_pyfunction!(pr_counts, m)?)?;
    m.add_class::<Curve>()?;
    m.add_class::<RowScan>()?;
    m.add_class::<GroundTruth>()?;
    Ok(())
}
