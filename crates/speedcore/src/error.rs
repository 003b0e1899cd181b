//! The one error type of speedcore. Decoding never returns errors (bad bytes are counted, not raised);
//! errors come from invalid arguments to encoders and estimators.
use std::fmt;

/// Everything speedcore can refuse, with a message that says what was wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Error {
    /// An encoder was given something the wire protocol cannot carry.
    Frame(String),
    /// An estimator was given an invalid parameter.
    Parameter(String),
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Frame(msg) => write!(f, "frame: {msg}"),
            Error::Parameter(msg) => write!(f, "parameter: {msg}"),
        }
    }
}

impl std::error::Error for Error {}

/// The result of every fallible speedcore call.
pub type Result<T> = std::result::Result<T, Error>;
