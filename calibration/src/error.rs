//! The error type of every calibration routine and of the file loader.

use core::fmt;

/// One problem found while validating a calibration file, named by its key
/// (`cameras[1].world_T_camera.quaternion_xyzw`).
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    /// The dotted key path of the offending value.
    pub key: String,
    /// What is wrong with it.
    pub message: String,
}

impl Problem {
    /// A problem at `key`.
    pub fn new(key: impl Into<String>, message: impl Into<String>) -> Self {
        Self { key: key.into(), message: message.into() }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.key, self.message)
    }
}

/// Why a calibration could not be computed, loaded or saved.
#[derive(Clone, Debug, PartialEq)]
pub enum CalibError {
    /// A file could not be read or written.
    Io {
        /// The file.
        path: String,
        /// The operating system's message.
        message: String,
    },
    /// The text is not TOML.
    Syntax(String),
    /// The file is TOML but breaks the format; every problem names its key.
    Invalid(Vec<Problem>),
    /// Fewer samples than the problem needs.
    TooFew {
        /// What was counted ("point pairs", "poses").
        what: &'static str,
        /// How many were given (after outlier rejection, where it applies).
        got: usize,
        /// How many are needed.
        need: usize,
    },
    /// The samples do not determine the answer (collinear points, pure
    /// translations, rotations about one axis only).
    Degenerate(String),
    /// An input value is unusable (non-finite, mismatched lengths).
    BadInput(String),
    /// The samples contradict each other beyond what noise explains.
    Inconsistent(String),
    /// Too many samples were rejected as outliers.
    TooManyOutliers {
        /// Samples kept.
        inliers: usize,
        /// Samples given.
        total: usize,
        /// Samples that must be kept.
        need: usize,
    },
}

impl fmt::Display for CalibError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CalibError::Io { path, message } => write!(f, "{path}: {message}"),
            CalibError::Syntax(m) => write!(f, "not valid TOML: {m}"),
            CalibError::Invalid(problems) => {
                let lines: Vec<String> = problems.iter().map(|p| p.to_string()).collect();
                write!(f, "{}", lines.join("; "))
            }
            CalibError::TooFew { what, got, need } => write!(f, "too few {what}: got {got}, need at least {need}"),
            CalibError::Degenerate(m) => write!(f, "degenerate input: {m}"),
            CalibError::BadInput(m) => write!(f, "bad input: {m}"),
            CalibError::Inconsistent(m) => write!(f, "inconsistent input: {m}"),
            CalibError::TooManyOutliers { inliers, total, need } => write!(
                f,
                "too many outliers: only {inliers} of {total} samples agree with the fit, need at least {need} \
                 (raise the threshold or check the data)"
            ),
        }
    }
}

impl std::error::Error for CalibError {}
