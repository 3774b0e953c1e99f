//! One error type for the engine. Messages name the op and the shapes, or the file,
//! topic and time, so a user can act on them without a debugger.
use std::fmt;

#[derive(Debug)]
pub enum Error {
    /// No usable adapter; the message names the fix.
    NoAdapter(String),
    /// The adapter cannot hold what was asked of it.
    Limits(String),
    /// A tensor op got shapes it cannot work with.
    Shape {
        op: &'static str,
        detail: String,
    },
    /// Bad or unusable driving data.
    Data(String),
    /// A checkpoint or config problem.
    Config(String),
    /// A training run stopped on a non-finite value.
    NonFinite(String),
    Io(std::io::Error),
    Gpu(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::NoAdapter(m) => write!(f, "no GPU adapter: {m}"),
            Error::Limits(m) => write!(f, "adapter limits: {m}"),
            Error::Shape { op, detail } => write!(f, "{op}: {detail}"),
            Error::Data(m) => write!(f, "data: {m}"),
            Error::Config(m) => write!(f, "config: {m}"),
            Error::NonFinite(m) => write!(f, "non-finite value: {m}"),
            Error::Io(e) => write!(f, "io: {e}"),
            Error::Gpu(m) => write!(f, "gpu: {m}"),
        }
    }
}

impl std::error::Error for Error {}

impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::Io(e)
    }
}

/// Shorthand for a shape error: `shape_err("matmul", format!(...))`.
pub fn shape_err<T>(op: &'static str, detail: impl Into<String>) -> Result<T> {
    Err(Error::Shape {
        op,
        detail: detail.into(),
    })
}
