//! Errors of the core kernels. The Python binding maps `InvalidArgument` to `ValueError`
//! (the message starts with the argument's name) and `Interrupted` to the pending Python
//! exception (normally `KeyboardInterrupt`).

use std::fmt;

/// Everything a kernel can refuse.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// An argument is outside what the kernel accepts; `name` is the argument's name.
    InvalidArgument { name: &'static str, message: String },
    /// The caller's interrupt check asked the kernel to stop.
    Interrupted,
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::InvalidArgument { name, message } => write!(f, "{name}: {message}"),
            Error::Interrupted => write!(f, "interrupted"),
        }
    }
}

impl std::error::Error for Error {}

/// Shorthand for the kernels' results.
pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn invalid(name: &'static str, message: impl Into<String>) -> Error {
    Error::InvalidArgument {
        name,
        message: message.into(),
    }
}
