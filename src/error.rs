//! One error type for the engine. Messages name the op and the shapes, or the file,
//! topic and time, so a user can act on them without a debugger.
use std::fmt;
use std::path::Path;

#[derive(Debug)]
pub enum Error {
    /// No usable adapter; the message names the fix.
    NoAdapter(String),
    /// The adapter cannot hold what was asked of it.
    Limits(String),
    /// A tensor op got shapes it cannot work with.
    Shape { op: &'static str, detail: String },
    /// Bad or unusable driving data.
    Data(String),
    /// A bad user setting: config file, command-line flag or environment variable.
    Config(String),
    /// A file that is not a usable checkpoint or weights file, or lacks what is asked of it.
    Checkpoint(String),
    /// A file-system operation failed; the message names the path.
    Io(String),
    /// The program used an API wrongly (autodiff, optimizer, kernel arguments): a bug, not
    /// something a user can fix in their config or data.
    Misuse(String),
    /// A training run stopped on a non-finite value.
    NonFinite(String),
    /// The device failed or refused a request.
    Gpu(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::NoAdapter(m) => write!(f, "no GPU adapter: {m}"),
            Error::Limits(m) => write!(f, "adapter limits: {m}"),
            Error::Shape { op, detail } => write!(f, "shape: {op}: {detail}"),
            Error::Data(m) => write!(f, "data: {m}"),
            Error::Config(m) => write!(f, "config: {m}"),
            Error::Checkpoint(m) => write!(f, "checkpoint: {m}"),
            Error::Io(m) => write!(f, "io: {m}"),
            Error::Misuse(m) => write!(f, "program misuse: {m}"),
            Error::NonFinite(m) => write!(f, "non-finite value: {m}"),
            Error::Gpu(m) => write!(f, "gpu: {m}"),
        }
    }
}

impl std::error::Error for Error {}

/// For `?` where the failing path is not at hand; `Error::io(path)` names it.
impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::Io(e.to_string())
    }
}

impl Error {
    /// `.map_err(Error::io(path))`: an I/O failure on `path`, named in the message.
    pub fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
        move |e| Error::Io(format!("{}: {e}", path.display()))
    }
}

/// Shorthand for a shape error: `shape_err("matmul", format!(...))`.
pub fn shape_err<T>(op: &'static str, detail: impl Into<String>) -> Result<T> {
    Err(Error::Shape {
        op,
        detail: detail.into(),
    })
}
