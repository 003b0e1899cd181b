//! Array conversion and GIL helpers shared by the binding's modules.
use std::borrow::Cow;

use numpy::{
    AllowTypeChange, BorrowError, Element, PyArray1, PyArrayDescrMethods, PyArrayLike1,
    PyArrayLike2, PyArrayMethods, PyReadwriteArray1, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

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

/// Batches at least this long have the pages of their output columns touched ahead on a second thread.
pub const TOUCH_AHEAD_MIN_SAMPLES: usize = 1 << 18;

/// Runs `run` over `z` and its two output columns chunk by chunk (in order, so a filter that carries its state
/// across calls gives the same values as one call on the whole), while a second thread writes one value per
/// 4 KiB page of the chunks ahead. Writing new memory the first time costs a page fault in which the kernel
/// zeroes the page (a third of a fresh 2 M-sample `KalmanRate.process`); this way the faults are taken on the
/// other core while the filter runs. Below [`TOUCH_AHEAD_MIN_SAMPLES`] one call, on this thread.
pub fn touch_ahead<E>(
    z: &[f64],
    w: &mut [f64],
    b: &mut [f64],
    mut run: impl FnMut(&[f64], &mut [f64], &mut [f64]) -> Result<(), E>,
) -> Result<(), E> {
    const CHUNK: usize = 1 << 16; // samples: 512 KiB per column
    const PAGE: usize = 4096 / std::mem::size_of::<f64>();
    if z.len() < TOUCH_AHEAD_MIN_SAMPLES {
        return run(z, w, b);
    }
    std::thread::scope(|s| {
        let (touched, ready) = std::sync::mpsc::channel();
        s.spawn(move || {
            for (w, b) in w.chunks_mut(CHUNK).zip(b.chunks_mut(CHUNK)) {
                for col in [&mut *w, &mut *b] {
                    col.iter_mut().step_by(PAGE).for_each(|v| *v = 0.0);
                }
                if touched.send((w, b)).is_err() {
                    return; // run failed: nothing more to touch
                }
            }
        });
        for (z, (w, b)) in z.chunks(CHUNK).zip(ready) {
            run(z, w, b)?;
        }
        Ok(())
    })
}

/// A caller's `out=` column for `n` values (numpy's convention): a writeable, C-contiguous float64 array of
/// shape (n,). ParameterError naming `name` otherwise.
pub fn out_col<'py>(
    name: &str,
    a: &Bound<'py, PyAny>,
    n: usize,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let err = |what: String| ParameterError::new_err(format!("{name}: {what}"));
    let untyped = a
        .cast::<PyUntypedArray>()
        .map_err(|_| err(format!("must be a numpy array, got {}", type_name(a))))?;
    let dtype = untyped.dtype();
    if !dtype.is_equiv_to(&numpy::dtype::<f64>(a.py())) {
        return Err(err(format!("must have dtype float64, got {dtype}")));
    }
    if untyped.shape() != [n] {
        return Err(err(format!(
            "must have shape ({n},) like the input, got {}",
            py_shape(untyped.shape())
        )));
    }
    if !untyped.is_c_contiguous() {
        return Err(err("must be C-contiguous".into()));
    }
    Ok(a.cast::<PyArray1<f64>>()?.clone())
}

/// `out=(a, b, ...)` of a batch call with `K` output columns of `n` values, checked by [`out_col`].
pub fn out_cols<'py, const K: usize>(
    out: &Bound<'py, PyAny>,
    names: [&str; K],
    n: usize,
) -> PyResult<[Bound<'py, PyArray1<f64>>; K]> {
    let items = out
        .cast::<PyTuple>()
        .ok()
        .filter(|t| t.len() == K)
        .ok_or_else(|| {
            ParameterError::new_err(format!(
                "out: must be a tuple of {K} float64 arrays ({}), got {}",
                names.join(", "),
                type_name(out)
            ))
        })?;
    let mut cols = Vec::with_capacity(K);
    for (i, (item, name)) in items.iter().zip(names).enumerate() {
        cols.push(out_col(&format!("out[{i}] ({name})"), &item, n)?);
    }
    Ok(cols.try_into().expect("K columns"))
}

/// `K` new float64 columns of `n` values in one numpy allocation of shape (K, n), returned as its rows (views
/// sharing the one buffer), uninitialised: the filter writes each value once. numpy's allocator marks large
/// buffers for transparent huge pages, so writing them the first time takes one page fault per 2 MiB, where a
/// Rust `Vec` takes one per 4 KiB (a fresh 2 M-sample `KalmanRate.process`: about 3 x faster).
pub fn new_cols<'py, const K: usize>(
    py: Python<'py>,
    n: usize,
) -> PyResult<[Bound<'py, PyArray1<f64>>; K]> {
    let block = py.import("numpy")?.getattr("empty")?.call1(((K, n),))?;
    let mut cols = Vec::with_capacity(K);
    for i in 0..K {
        cols.push(block.get_item(i)?.cast_into::<PyArray1<f64>>()?);
    }
    Ok(cols.try_into().expect("K rows"))
}

/// Borrows an output column for writing (with the GIL released afterwards): ParameterError naming `name` if
/// it is read-only or shares memory with an input or another output.
pub fn write_col<'py>(
    name: &str,
    a: &Bound<'py, PyArray1<f64>>,
) -> PyResult<PyReadwriteArray1<'py, f64>> {
    a.try_readwrite().map_err(|e| {
        ParameterError::new_err(match e {
            BorrowError::NotWriteable => format!("{name}: must be writeable"),
            _ => format!("{name}: must not share memory with the input or another output"),
        })
    })
}

/// A shape as Python prints it: `(3,)`, `(10, 2)`.
fn py_shape(shape: &[usize]) -> String {
    match shape {
        [d] => format!("({d},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn type_name(a: &Bound<'_, PyAny>) -> String {
    a.get_type()
        .name()
        .map_or_else(|_| "?".into(), |n| n.to_string())
}
