//! Array conversion and GIL helpers shared by the binding's modules.
use std::borrow::Cow;

use numpy::{AllowTypeChange, Element, PyArrayLike1, PyArrayLike2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::ParameterError;

/// Batches at least this long run with the GIL released (shorter ones are not worth the re-acquisition, which
/// can wait for another thread's switch interval).
pub const DETACH_MIN_SAMPLES: usize = 4096;
/// Byte chunks at least this long are decoded with the GIL released.
pub const DETACH_MIN_BYTES: usize = 16 * 1024;

/// The array's data as a slice: borrowed when contiguous, else copied.
pub fn slice1<'a, T: Element + Copy>(a: &'a PyArrayLike1<'_, T, AllowTypeChange>) -> Cow<'a, [T]> {
    match a.as_slice() {
        Ok(s) => Cow::Borrowed(s),
        Err(_) => Cow::Owned(a.as_array().to_vec()),
    }
}

/// An (N, 3) array as a row-major slice of 3N values: borrowed when C-contiguous, else copied.
pub fn rows3<'a>(
    name: &str,
    a: &'a PyArrayLike2<'_, f64, AllowTypeChange>,
) -> PyResult<Cow<'a, [f64]>> {
    if a.shape()[1] != 3 {
        return Err(ParameterError::new_err(format!(
            "{name}: must have shape (N, 3), got {:?}",
            a.shape()
        )));
    }
    // as_slice() also accepts Fortran order, whose memory is column-major: borrow only C-contiguous data.
    Ok(match a.as_slice() {
        Ok(s) if a.is_c_contiguous() => Cow::Borrowed(s),
        _ => Cow::Owned(a.as_array().iter().copied().collect()),
    })
}

/// Runs `f` with the GIL released if `n` is large.
pub fn maybe_detach<T: Send>(py: Python<'_>, n: usize, f: impl FnOnce() -> T + Send) -> T {
    if n >= DETACH_MIN_SAMPLES {
        py.detach(f)
    } else {
        f()
    }
}
