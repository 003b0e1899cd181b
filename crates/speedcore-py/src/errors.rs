//! Python exception tree: SpeedcoreError <- FrameError, ParameterError; one conversion from speedcore::Error.
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;

create_exception!(
    speedcore,
    SpeedcoreError,
    PyException,
    "Base of every error raised by speedcore."
);
create_exception!(
    speedcore,
    FrameError,
    SpeedcoreError,
    "The wire protocol cannot carry what was given."
);
create_exception!(
    speedcore,
    ParameterError,
    SpeedcoreError,
    "An estimator parameter is invalid."
);

/// Converts a speedcore error into the matching Python exception.
pub fn to_py(err: speedcore::Error) -> PyErr {
    match err {
        speedcore::Error::Frame(msg) => FrameError::new_err(msg),
        speedcore::Error::Parameter(msg) => ParameterError::new_err(msg),
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("SpeedcoreError", py.get_type::<SpeedcoreError>())?;
    m.add("FrameError", py.get_type::<FrameError>())?;
    m.add("ParameterError", py.get_type::<ParameterError>())?;
    Ok(())
}
