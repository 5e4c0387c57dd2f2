//! Bindings for railfbg-ingest: frames, capture files, the converter and the calibration fits.

mod calibrate;
mod capture;
mod synth;

use numpy::{PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use railfbg_ingest::frame::{self, Axis, GratingEntry, StreamLayout};

/// Every Rust error becomes a Python exception with the Rust message (see crate::errors).
pub(crate) use crate::errors::ingest_err as to_py;
pub(crate) use crate::errors::FrameError;

fn contiguous_u16<'a>(
    counts: &'a PyReadonlyArray2<'_, u16>,
    n_channels: usize,
) -> PyResult<&'a [u16]> {
    let shape = counts.shape();
    if shape[1] != n_channels {
        return Err(PyValueError::new_err(format!(
            "counts has {} channels per sample, expected {n_channels}",
            shape[1]
        )));
    }
    counts.as_slice().map_err(|_| {
        PyValueError::new_err("counts must be a C-contiguous uint16 array (np.ascontiguousarray)")
    })
}

fn layout_from_py(d: &Bound<'_, PyDict>) -> PyResult<StreamLayout> {
    let get = |k: &str| -> PyResult<Bound<'_, PyAny>> {
        d.get_item(k)?
            .ok_or_else(|| PyValueError::new_err(format!("layout: missing {k:?}")))
    };
    let mut gratings = Vec::new();
    for (i, item) in get("gratings")?.try_iter()?.enumerate() {
        let (lo, hi, set, axis): (u16, u16, u8, String) = item?.extract().map_err(|e| {
            PyValueError::new_err(format!(
                "layout: gratings[{i}] must be (lo, hi, set, axis): {e}"
            ))
        })?;
        let axis = Axis::from_name(&axis)
            .ok_or_else(|| PyValueError::new_err(format!("layout: gratings[{i}] axis {axis:?}")))?;
        gratings.push(GratingEntry {
            channel_lo: lo,
            channel_hi: hi,
            set,
            axis,
        });
    }
    let layout = StreamLayout {
        interrogator_id: get("interrogator_id")?.extract()?,
        sample_rate_hz: get("sample_rate_hz")?.extract()?,
        n_channels: get("n_channels")?.extract()?,
        gratings,
    };
    layout.validate(0).map_err(to_py)?;
    Ok(layout)
}

fn layout_to_py<'py>(py: Python<'py>, l: &StreamLayout) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("interrogator_id", l.interrogator_id)?;
    d.set_item("sample_rate_hz", l.sample_rate_hz)?;
    d.set_item("n_channels", l.n_channels)?;
    let g = PyList::empty(py);
    for e in &l.gratings {
        g.append((e.channel_lo, e.channel_hi, e.set, e.axis.name()))?;
    }
    d.set_item("gratings", g)?;
    Ok(d)
}

/// Add the ingest classes and functions to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("FRAME_VERSION", frame::VERSION)?;
    m.add("CAPTURE_VERSION", railfbg_ingest::capture::FILE_VERSION)?;
    capture::register(m)?;
    calibrate::register(m)?;
    synth::register(m)
}
