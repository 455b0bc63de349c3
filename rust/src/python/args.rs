//! Conversion of the scalar and output arguments of every `_core` function: the one place
//! where their Python types are checked. Each converter names its argument in the error:
//! a wrong type is a `TypeError`, an integer that does not fit a machine word a
//! `ParameterError`; the allowed ranges are the core's (`SsimParams::kernel`,
//! `parallel::Threads::new`, ...), so every function applies the same rule.
//!
//! The `*_arg` functions are used as `#[pyo3(from_py_with = args::threads_arg)]`. Array
//! arguments that accept two element types are [`EitherArray`]s, read with [`with_view!`].

use numpy::ndarray::{Dimension, Ix1, Ix2, Ix3};
use numpy::{
    Element, PyArray2, PyArrayDescrMethods, PyArrayMethods, PyReadonlyArray, PyReadwriteArray2, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyString;
use pyo3::Borrowed;

use super::{to_py, ParameterError, ShapeError};
use crate::parallel::threads_error;

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type().name().map_or_else(|_| "object".to_owned(), |n| n.to_string())
}

fn type_error(name: &str, want: &str, obj: &Bound<'_, PyAny>) -> PyErr {
    PyTypeError::new_err(format!("{name}: expected {want}, got {}", type_name(obj)))
}

/// Python's and NumPy's bools, which are not accepted as integers.
fn is_bool(obj: &Bound<'_, PyAny>) -> bool {
    matches!(type_name(obj).as_str(), "bool" | "bool_")
}

/// An array argument of element type `T1` or `T2` (tried in that order), `D`-dimensional.
/// Neither converts: any other dtype or dimension is a `TypeError` naming the two accepted.
pub(crate) enum EitherArray<'py, T1: Element, T2: Element, D: Dimension> {
    T1(PyReadonlyArray<'py, T1, D>),
    T2(PyReadonlyArray<'py, T2, D>),
}

/// Maps in either float dtype: `Floats<'py, Ix2>` is one (H, W) map, `Ix3` a stack of them.
pub(crate) type Floats<'py, D> = EitherArray<'py, f32, f64, D>;
/// A flat vector in either float dtype.
pub(crate) type Floats1<'py> = Floats<'py, Ix1>;
/// A matrix in either float dtype.
pub(crate) type Floats2<'py> = Floats<'py, Ix2>;
/// A stack of maps in either float dtype.
pub(crate) type Floats3<'py> = Floats<'py, Ix3>;

fn dtype_name<T: Element>(py: Python<'_>) -> String {
    numpy::dtype::<T>(py).typeobj().name().map_or_else(|_| "?".to_owned(), |n| n.to_string())
}

impl<'a, 'py, T1: Element + 'a, T2: Element + 'a, D: Dimension + 'a> FromPyObject<'a, 'py>
    for EitherArray<'py, T1, T2, D>
{
    type Error = PyErr;

    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        if let Ok(a) = obj.extract::<PyReadonlyArray<'py, T1, D>>() {
            return Ok(Self::T1(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArray<'py, T2, D>>() {
            return Ok(Self::T2(a));
        }
        let py = obj.py();
        let got = match obj.cast::<PyUntypedArray>() {
            Ok(a) => format!("{} array of shape {:?}", a.dtype(), a.shape()),
            Err(_) => type_name(&obj),
        };
        let ndim = D::NDIM.map_or_else(|| "any".to_owned(), |n| n.to_string());
        Err(PyTypeError::new_err(format!(
            "expected a {ndim}-D {} or {} array, got {got}",
            dtype_name::<T1>(py),
            dtype_name::<T2>(py)
        )))
    }
}

/// Evaluates `$body` with `$v` bound to the `ndarray` view of an [`EitherArray`] `$m`,
/// whichever its element type (the body is compiled for both).
macro_rules! with_view {
    ($m:expr, |$v:ident| $body:expr) => {
        match $m {
            $crate::python::args::EitherArray::T1(a) => {
                let $v = a.as_array();
                $body
            }
            $crate::python::args::EitherArray::T2(a) => {
                let $v = a.as_array();
                $body
            }
        }
    };
}
pub(crate) use with_view;

/// An integer argument: `Ok(Ok(n))`, or `Ok(Err(text))` for an integer that is negative or
/// does not fit a `usize` (as the user wrote it).
fn int(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<std::result::Result<usize, String>> {
    if is_bool(obj) {
        return Err(type_error(name, "an int", obj));
    }
    match obj.extract::<usize>() {
        Ok(n) => Ok(Ok(n)),
        Err(e) if e.is_instance_of::<pyo3::exceptions::PyOverflowError>(obj.py()) => Ok(Err(obj.str()?.to_string())),
        Err(_) => Err(type_error(name, "an int", obj)),
    }
}

/// A count: a non-negative integer.
pub(crate) fn count(obj: &Bound<'_, PyAny>, name: &'static str) -> PyResult<usize> {
    int(obj, name)?.map_err(|text| {
        ParameterError::new_err(format!("{name}: must be a non-negative integer below 2**64, got {text}"))
    })
}

/// `None`, or the argument as `conv` converts it.
fn optional<T>(
    obj: &Bound<'_, PyAny>,
    name: &'static str,
    conv: fn(&Bound<'_, PyAny>, &'static str) -> PyResult<T>,
) -> PyResult<Option<T>> {
    if obj.is_none() {
        Ok(None)
    } else {
        conv(obj, name).map(Some)
    }
}

/// An optional count (`None` passes through).
pub(crate) fn opt_count(obj: &Bound<'_, PyAny>, name: &'static str) -> PyResult<Option<usize>> {
    optional(obj, name, count)
}

/// A real number (ints and NumPy scalars included).
pub(crate) fn float(obj: &Bound<'_, PyAny>, name: &'static str) -> PyResult<f64> {
    if obj.is_instance_of::<PyString>() {
        return Err(type_error(name, "a number", obj));
    }
    obj.extract::<f64>().map_err(|_| type_error(name, "a number", obj))
}

/// An optional real number.
pub(crate) fn opt_float(obj: &Bound<'_, PyAny>, name: &'static str) -> PyResult<Option<f64>> {
    optional(obj, name, float)
}

/// A string option (its allowed values are the core's `FromStr`).
pub(crate) fn string(obj: &Bound<'_, PyAny>, name: &'static str) -> PyResult<String> {
    match obj.cast::<PyString>() {
        Ok(s) => s.extract::<String>(),
        Err(_) => Err(type_error(name, "a str", obj)),
    }
}

/// A bool (Python's or NumPy's).
pub(crate) fn flag(obj: &Bound<'_, PyAny>, name: &'static str) -> PyResult<bool> {
    if !is_bool(obj) {
        return Err(type_error(name, "a bool", obj));
    }
    obj.extract::<bool>().map_err(|_| type_error(name, "a bool", obj))
}

/// `threads`: `None` (all cores) or a count, whose range [`crate::parallel::Threads::new`]
/// checks; an integer beyond a machine word gets the same message here.
pub(crate) fn threads_arg(obj: &Bound<'_, PyAny>) -> PyResult<Option<usize>> {
    if obj.is_none() {
        return Ok(None);
    }
    match int(obj, "threads")? {
        Ok(n) => Ok(Some(n)),
        Err(text) => Err(to_py(threads_error(&text))),
    }
}

/// A writable 2-D float32 array argument (`out`, `scores`, `diff`), borrowed for writing:
/// one that is not a float32 ndarray, is read-only or shares memory with an input is a
/// `ShapeError` naming it.
pub(crate) fn writable_f32<'py>(obj: &Bound<'py, PyAny>, name: &'static str) -> PyResult<PyReadwriteArray2<'py, f32>> {
    writable(obj, name, "float32")
}

/// A writable 2-D numpy array of `T` (named `tname` in messages), e.g. an `np.memmap`.
pub(crate) fn writable<'py, T: numpy::Element>(
    obj: &Bound<'py, PyAny>,
    name: &'static str,
    tname: &str,
) -> PyResult<PyReadwriteArray2<'py, T>> {
    let Ok(arr) = obj.cast::<PyUntypedArray>() else {
        return Err(ShapeError::new_err(format!("{name}: expected a numpy array, got {}", type_name(obj))));
    };
    let dtype = arr.dtype();
    if !dtype.is_equiv_to(&numpy::dtype::<T>(obj.py())) {
        let shown = dtype.str().map_or_else(|_| "?".to_owned(), |s| s.to_string());
        let native = if dtype.is_native_byteorder() == Some(false) { " (native byte order)" } else { "" };
        return Err(ShapeError::new_err(format!("{name}: expected dtype {tname}{native}, got {shown}")));
    }
    if arr.ndim() != 2 {
        return Err(ShapeError::new_err(format!("{name}: expected a 2-D array, got shape {:?}", arr.shape())));
    }
    let Ok(arr) = obj.cast::<PyArray2<T>>() else {
        return Err(ShapeError::new_err(format!("{name}: expected a 2-D {tname} array")));
    };
    arr.try_readwrite().map_err(|e| match e {
        numpy::BorrowError::NotWriteable => ShapeError::new_err(format!("{name}: array is read-only")),
        _ => ShapeError::new_err(format!(
            "{name}: shares memory with an input array (or is in use by another call); pass a separate array"
        )),
    })
}

/// The `out=` convention of the functions that fill a 2-D array of `T` (named `tname` in
/// messages): with an `out` that is not `None`, `fill` writes into it (borrowed by
/// [`writable`] as argument `name`) and the result is `None`; otherwise `fill` writes into a
/// new array of zeros of shape `shape()`, which is the result.
pub(crate) fn fill_out<'py, T: Element + Default + Clone>(
    py: Python<'py>,
    out: Option<Bound<'py, PyAny>>,
    name: &'static str,
    tname: &str,
    shape: impl FnOnce() -> PyResult<(usize, usize)>,
    fill: impl FnOnce(ndarray::ArrayViewMut2<'_, T>) -> PyResult<()>,
) -> PyResult<Option<Bound<'py, PyArray2<T>>>> {
    match out.filter(|o| !o.is_none()) {
        Some(out) => {
            let mut out = writable::<T>(&out, name, tname)?;
            fill(out.as_array_mut())?;
            Ok(None)
        }
        None => {
            let mut res = ndarray::Array2::<T>::from_elem(shape()?, T::default());
            fill(res.view_mut())?;
            Ok(Some(numpy::IntoPyArray::into_pyarray(res, py)))
        }
    }
}

/// `fn $f(obj) -> PyResult<$t> { $conv(obj, "$name") }` for each argument, for `from_py_with`.
macro_rules! named {
    ($($f:ident: $conv:ident($name:literal) -> $t:ty;)*) => {
        $(
            #[doc = concat!("The `", $name, "` argument (see [`", stringify!($conv), "`]).")]
            pub(crate) fn $f(obj: &Bound<'_, PyAny>) -> PyResult<$t> {
                $conv(obj, $name)
            }
        )*
    };
}

named! {
    win_size_arg: opt_count("win_size") -> Option<usize>;
    sigma_arg: float("sigma") -> f64;
    data_range_arg: float("data_range") -> f64;
    k1_arg: float("k1") -> f64;
    k2_arg: float("k2") -> f64;
    window_arg: string("window") -> String;
    normalize_arg: flag("normalize") -> bool;
    higher_is_better_arg: flag("higher_is_better") -> bool;
    protocol_arg: string("protocol") -> String;
    binned_arg: opt_count("binned") -> Option<usize>;
    ds_arg: count("ds") -> usize;
    r_arg: count("r") -> usize;
    r_window_arg: count("r_window") -> usize;
    border_arg: string("border") -> String;
    return_scores_arg: flag("return_scores") -> bool;
    vmin_arg: float("vmin") -> f64;
    vmax_arg: float("vmax") -> f64;
    v_step_arg: opt_float("v_step") -> Option<f64>;
    fan_out_arg: count("fan_out") -> usize;
    hidden_cost_arg: float("hidden_cost") -> f64;
}
