//! Rust errors to Python exceptions: the one mapping of the crate.
//!
//! The exception classes are railfbg.errors' (imported, not created here): pyo3's
//! `create_exception!` takes one base class, and they need two (`RailfbgError` and the builtin
//! callers already catch). `railfbg._core.FrameError is railfbg.errors.FrameError`.
//!
//! | Rust error                                   | Python exception                  |
//! |----------------------------------------------|-----------------------------------|
//! | `IngestError::Io`, `EngineError::{Bind, Io}` | `OSError`                         |
//! | `IngestError::{Calibration, Json}`           | `CalibrationError` (`ValueError`) |
//! | `IngestError::{Shape, Fit}`                  | `ValueError`                      |
//! | any other `IngestError` (frames, captures)   | `FrameError` (`ValueError`)       |
//! | `EngineError::Ingest`                        | as its `IngestError`              |
//! | `EngineError::{Config, Decimate, Wavelet, Ring}`, `DecimateError`, `WaveletError`, `RingError` | `ValueError` |
//! | `EngineError::Thread`                        | `EngineError` (`RuntimeError`)    |
//!
//! The message is always the Rust error's `Display` (which names the field, file or frame).

use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;

use railfbg_engine::EngineError as RsEngineError;
use railfbg_ingest::IngestError;

pyo3::import_exception!(railfbg.errors, FrameError);
pyo3::import_exception!(railfbg.errors, CalibrationError);
pyo3::import_exception!(railfbg.errors, EngineError);
pyo3::import_exception!(railfbg.errors, EndOfStream);

/// The Python class an error becomes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Class {
    Os,
    Value,
    Frame,
    Calibration,
    Engine,
}

fn ingest_class(e: &IngestError) -> Class {
    match e {
        IngestError::Io { .. } => Class::Os,
        IngestError::Calibration { .. } | IngestError::Json(_) => Class::Calibration,
        IngestError::Shape(_) | IngestError::Fit(_) => Class::Value,
        _ => Class::Frame,
    }
}

fn engine_class(e: &RsEngineError) -> Class {
    match e {
        RsEngineError::Ingest { source, .. } => ingest_class(source),
        RsEngineError::Bind { .. } | RsEngineError::Io { .. } => Class::Os,
        RsEngineError::Thread { .. } => Class::Engine,
        _ => Class::Value,
    }
}

fn raise(class: Class, message: String) -> PyErr {
    match class {
        Class::Os => PyOSError::new_err(message),
        Class::Value => PyValueError::new_err(message),
        Class::Frame => FrameError::new_err(message),
        Class::Calibration => CalibrationError::new_err(message),
        Class::Engine => EngineError::new_err(message),
    }
}

/// An ingest error as Python sees it.
pub(crate) fn ingest_err(e: IngestError) -> PyErr {
    raise(ingest_class(&e), e.to_string())
}

/// An ingest error, with what was being done (``"{context}: {error}"``).
pub(crate) fn ingest_err_in(context: &str, e: IngestError) -> PyErr {
    raise(ingest_class(&e), format!("{context}: {e}"))
}

/// An engine (or chain) error as Python sees it.
pub(crate) fn engine_err(e: RsEngineError) -> PyErr {
    raise(engine_class(&e), e.to_string())
}

/// A bad-argument error of the DSP crates (decimate, wavelet, ring) as Python sees it.
pub(crate) fn value_err(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Put railfbg.errors' classes on the module (importing it first, so a missing module is an
/// ImportError here and not a panic at the first raise).
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    py.import("railfbg.errors")?;
    m.add("FrameError", py.get_type::<FrameError>())?;
    m.add("CalibrationError", py.get_type::<CalibrationError>())?;
    m.add("EngineError", py.get_type::<EngineError>())?;
    m.add("EndOfStream", py.get_type::<EndOfStream>())?;
    Ok(())
}
