//! The library's error type. Every variant names the file, tensor or key at
//! fault, so a user can fix their input without reading the source.

use std::path::PathBuf;

/// Errors returned by the library. The binary wraps them with `anyhow`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An operating-system error while reading or writing `path`. The OS
    /// error is part of the message (not a separate `source`), so printing
    /// the cause chain does not repeat it.
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    /// A whole file is malformed (bad header, wrong dtype, wrong shape...).
    #[error("{}: {msg}", path.display())]
    Format { path: PathBuf, msg: String },
    /// One line of a text file is malformed (1-based line number).
    #[error("{}:{line}: {msg}", path.display())]
    Line {
        path: PathBuf,
        line: usize,
        msg: String,
    },
    /// A model file is inconsistent: unknown key, impossible wiring, bad shape.
    /// `at` names the file and the layer or key.
    #[error("model {at}: {msg}")]
    Model { at: String, msg: String },
    /// A weight tensor is missing, extra or mis-shaped.
    #[error("tensor `{name}`: {msg}")]
    Tensor { name: String, msg: String },
    /// Input data is unusable (empty frame, non-finite values...).
    #[error("input {at}: {msg}")]
    Input { at: String, msg: String },
    /// A configuration value is out of range or contradicts another one.
    #[error("config: {0}")]
    Config(String),
    /// An output path exists and is not a regular file (a device, FIFO,
    /// directory...), or a symlink to one; it is never replaced.
    #[error("{}: refusing to write over {kind}", path.display())]
    NotRegular { path: PathBuf, kind: String },
    /// Another process holds the lock of an output.
    #[error("{}: another process is writing this output (lock {} is held)", path.display(), lock.display())]
    Locked { path: PathBuf, lock: PathBuf },
    /// Stored results (or a stored pair of files) do not match the inputs
    /// they must go with. `differs` names each differing key with the stored
    /// and the new value; `hint` says what to do.
    #[error("{}: made with other inputs ({}); {hint}", path.display(), differs.join("; "))]
    Mismatch {
        path: PathBuf,
        differs: Vec<String>,
        hint: String,
    },
    /// A run would need more memory than allowed; nothing was allocated.
    #[error("{what}: needs about {} but the limit is {} (raise it with --max-memory)", crate::error::fmt_bytes(*need), crate::error::fmt_bytes(*limit))]
    TooLarge { what: String, need: u64, limit: u64 },
}

/// Bytes as a short human figure (binary units, 3 significant digits).
pub fn fmt_bytes(n: u64) -> String {
    const UNITS: [&str; 6] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB"];
    let mut v = n as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{n} B")
    } else {
        format!("{v:.3} {} ({n} bytes)", UNITS[u])
    }
}

/// The library's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, err: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            err,
        }
    }

    /// A malformed file.
    pub fn format(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.into(),
            msg: msg.into(),
        }
    }
}
