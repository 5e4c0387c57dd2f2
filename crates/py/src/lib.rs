//! Python bindings for railfbg (`railfbg._core`). This is the only crate that knows Python: it
//! converts numpy arrays in and out, releases the GIL around work, and turns every Rust error
//! into a Python exception with a clear message.
#![deny(missing_docs)]
#![deny(unsafe_op_in_unsafe_fn)]

use pyo3::prelude::*;

mod dsp;
mod engine;
mod errors;
mod ingest;

/// The compiled core of railfbg.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    errors::register(m)?;
    ingest::register(m)?;
    dsp::register(m)?;
    engine::register(m)?;
    Ok(())
}
