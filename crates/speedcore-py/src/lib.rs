//! Thin pyo3 binding of speedcore as `inertial_gateway.speedcore`: type and error conversion only.
use pyo3::prelude::*;

mod arrays;
mod errors;
mod estimators;
mod inplane;
mod pipeline;
mod stream;
mod wire;

#[pymodule]
fn speedcore(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    errors::register(m)?;
    wire::register(m)?;
    estimators::register(m)?;
    inplane::register(m)?;
    pipeline::register(m)?;
    stream::register(m)?;
    Ok(())
}
