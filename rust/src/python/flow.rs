//! Glue for `rust/src/flow.rs` (network-flow matching).

use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{args, run_detached};
use crate::flow as core_flow;

/// The min-cost-flow association (`flow::FlowResult`).
#[pyclass(frozen, get_all, module = "ganloc._core")]
pub(super) struct FlowMatch {
    index: Py<PyArray1<i64>>,
    matched: Py<PyArray1<bool>>,
    node_cost: Py<PyArray1<f64>>,
    total_cost: f64,
}

/// See `ganloc.evaluation.flow.flow_match`.
#[pyfunction]
#[pyo3(signature = (cost, *, fan_out, hidden_cost))]
fn flow_match<'py>(
    py: Python<'py>,
    cost: PyReadonlyArray2<'py, f32>,
    #[pyo3(from_py_with = args::fan_out_arg)] fan_out: usize,
    #[pyo3(from_py_with = args::hidden_cost_arg)] hidden_cost: f64,
) -> PyResult<FlowMatch> {
    let c = cost.as_array();
    let r = run_detached(py, |kg| core_flow::flow_match(c, fan_out, hidden_cost, kg))?;
    Ok(FlowMatch {
        index: r.index.into_pyarray(py).unbind(),
        matched: r.matched.into_pyarray(py).unbind(),
        node_cost: r.node_cost.into_pyarray(py).unbind(),
        total_cost: r.total_cost,
    })
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(flow_match, m)?)?;
    m.add_class::<FlowMatch>()?;
    Ok(())
}
