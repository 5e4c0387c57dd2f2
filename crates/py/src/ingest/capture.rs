//! Capture files and datagram frames.

use std::fs::File;

use numpy::{IntoPyArray, PyArray2, PyArrayMethods, PyReadonlyArray2};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

use super::{contiguous_u16, layout_from_py, layout_to_py, to_py, FrameError};
use railfbg_ingest::capture::{FrameErrorRecord, ReadStats};
use railfbg_ingest::frame;
use railfbg_ingest::{CaptureReader, CaptureWriter, IngestError, OnError};

fn stats_to_py<'py>(py: Python<'py>, s: &ReadStats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("frames", s.frames)?;
    d.set_item("samples", s.samples)?;
    d.set_item("bad_frames", s.bad_frames)?;
    d.set_item("bytes_skipped", s.bytes_skipped)?;
    d.set_item("gaps", s.sequence.gaps)?;
    d.set_item("missing_frames", s.sequence.still_missing())?;
    d.set_item("duplicates", s.sequence.duplicates)?;
    d.set_item("late", s.sequence.late)?;
    d.set_item("stale", s.sequence.stale)?;
    Ok(d)
}

fn errors_to_py<'py>(py: Python<'py>, e: &[FrameErrorRecord]) -> PyResult<Bound<'py, PyList>> {
    let l = PyList::empty(py);
    for r in e {
        l.append((r.offset, r.message.as_str()))?;
    }
    Ok(l)
}

fn parse_on_error(on_error: &str) -> PyResult<OnError> {
    match on_error {
        "stop" => Ok(OnError::Stop),
        "resync" => Ok(OnError::Resync),
        other => Err(PyValueError::new_err(format!(
            "on_error must be \"stop\" or \"resync\", not {other:?}"
        ))),
    }
}

/// Encode one frame (a datagram) from a layout dict, sequence number, timestamp (ns) and
/// counts uint16[n, channels].
#[pyfunction]
fn encode_frame<'py>(
    py: Python<'py>,
    layout: &Bound<'py, PyDict>,
    sequence: u64,
    timestamp_ns: u64,
    counts: PyReadonlyArray2<'py, u16>,
) -> PyResult<Bound<'py, PyBytes>> {
    let layout = layout_from_py(layout)?;
    let c = contiguous_u16(&counts, usize::from(layout.n_channels))?;
    let mut out = Vec::new();
    frame::encode(&layout, sequence, timestamp_ns, c, &mut out).map_err(to_py)?;
    Ok(PyBytes::new(py, &out))
}

/// (counts uint16[n, channels], frame rows uint64[f, 7]).
type Block<'py> = (Bound<'py, PyArray2<u16>>, Bound<'py, PyArray2<u64>>);
/// (layout dict, sequence, timestamp_ns, counts).
type DecodedFrame<'py> = (Bound<'py, PyDict>, u64, u64, Bound<'py, PyArray2<u16>>);

/// Decode one frame (a datagram): returns (layout dict, sequence, timestamp_ns, counts uint16[n, channels]).
#[pyfunction]
fn decode_frame<'py>(py: Python<'py>, data: &[u8]) -> PyResult<DecodedFrame<'py>> {
    let view = frame::decode(data, 0).map_err(to_py)?;
    let mut counts = Vec::with_capacity(view.counts_le.len() / 2);
    view.extend_counts(&mut counts);
    let nc = usize::from(view.layout.n_channels);
    let arr = counts
        .into_pyarray(py)
        .reshape([view.info.n_samples as usize, nc])?;
    Ok((
        layout_to_py(py, &view.layout)?,
        view.info.sequence,
        view.info.timestamp_ns,
        arr,
    ))
}

/// Writes a capture file frame by frame.
///
/// Named `CaptureWriter` in Python (this name keeps it apart from the Rust type it wraps).
#[pyclass(module = "railfbg._core", name = "CaptureWriter")]
pub struct CaptureWriterPy {
    inner: Option<CaptureWriter<File>>,
    path: String,
}

impl CaptureWriterPy {
    fn writer(&mut self) -> PyResult<&mut CaptureWriter<File>> {
        self.inner
            .as_mut()
            .ok_or_else(|| PyValueError::new_err(format!("{}: capture already closed", self.path)))
    }
}

#[pymethods]
impl CaptureWriterPy {
    #[new]
    #[pyo3(signature = (path, layout, created_ns))]
    fn new(path: String, layout: &Bound<'_, PyDict>, created_ns: u64) -> PyResult<Self> {
        let layout = layout_from_py(layout)?;
        let file = File::create(&path).map_err(|e| PyOSError::new_err(format!("{path}: {e}")))?;
        let inner = CaptureWriter::new(file, layout, created_ns).map_err(to_py)?;
        Ok(Self {
            inner: Some(inner),
            path,
        })
    }

    /// Write counts uint16[n, channels] as frames of `samples_per_frame`, stamped from `t0_ns`.
    fn write_counts(
        &mut self,
        py: Python<'_>,
        counts: PyReadonlyArray2<'_, u16>,
        samples_per_frame: usize,
        t0_ns: u64,
    ) -> PyResult<()> {
        let w = self.writer()?;
        let c = contiguous_u16(&counts, usize::from(w.layout().n_channels))?;
        py.detach(|| w.write_counts(c, samples_per_frame, t0_ns))
            .map_err(to_py)
    }

    /// Write one frame with an explicit sequence number and timestamp.
    fn write_frame(
        &mut self,
        sequence: u64,
        timestamp_ns: u64,
        counts: PyReadonlyArray2<'_, u16>,
    ) -> PyResult<()> {
        let w = self.writer()?;
        let c = contiguous_u16(&counts, usize::from(w.layout().n_channels))?;
        w.write_frame(sequence, timestamp_ns, c).map_err(to_py)
    }

    /// Write bytes as they are (a recorded datagram, or deliberately damaged data in tests).
    fn write_raw(&mut self, data: &[u8]) -> PyResult<()> {
        self.writer()?.write_raw(data).map_err(to_py)
    }

    /// Flush and close. Safe to call twice.
    fn close(&mut self) -> PyResult<()> {
        if let Some(w) = self.inner.take() {
            let file = w.finish().map_err(to_py)?;
            file.sync_all()
                .map_err(|e| PyOSError::new_err(format!("{}: {e}", self.path)))?;
        }
        Ok(())
    }
}

/// Streams a capture file in blocks of whole frames; memory is one block whatever the file size.
///
/// Named `CaptureReader` in Python (this name keeps it apart from the Rust type it wraps).
#[pyclass(module = "railfbg._core", name = "CaptureReader")]
pub struct CaptureReaderPy {
    inner: CaptureReader<std::io::BufReader<File>>,
    pending: Option<IngestError>,
    path: String,
}

#[pymethods]
impl CaptureReaderPy {
    #[new]
    #[pyo3(signature = (path, on_error = "resync"))]
    fn new(path: String, on_error: &str) -> PyResult<Self> {
        let mode = parse_on_error(on_error)?;
        let file = File::open(&path).map_err(|e| PyOSError::new_err(format!("{path}: {e}")))?;
        let inner = CaptureReader::new(std::io::BufReader::with_capacity(1 << 16, file), mode)
            .map_err(|e| FrameError::new_err(format!("{path}: {e}")))?;
        Ok(Self {
            inner,
            pending: None,
            path,
        })
    }

    /// The stream layout dict, or None before the first good frame.
    #[getter]
    fn layout<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        self.inner.layout().map(|l| layout_to_py(py, l)).transpose()
    }

    /// Capture start time, ns since the epoch (UTC).
    #[getter]
    fn created_ns(&self) -> u64 {
        self.inner.header().created_ns
    }

    /// Counters: frames, samples, bad_frames, bytes_skipped, gaps, missing_frames, duplicates, late, stale.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        stats_to_py(py, &self.inner.stats())
    }

    /// Damaged regions so far: list of (byte offset, message).
    fn errors<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        errors_to_py(py, self.inner.errors())
    }

    /// Read whole frames until at least `max_samples` samples (or the end). Returns
    /// (counts uint16[n, channels], frames uint64[f, 7]) with frame columns offset, sequence,
    /// timestamp_ns, first_sample (within this block), n_samples, status, missing_before;
    /// None at the end. In "stop" mode a damaged frame raises FrameError after the frames before it
    /// have been returned.
    #[pyo3(signature = (max_samples = 65536))]
    fn read_block<'py>(
        &mut self,
        py: Python<'py>,
        max_samples: usize,
    ) -> PyResult<Option<Block<'py>>> {
        if let Some(err) = self.pending.take() {
            return Err(FrameError::new_err(format!("{}: {err}", self.path)));
        }
        let mut counts: Vec<u16> = Vec::new();
        let mut rows: Vec<u64> = Vec::new();
        let mut n_channels = 0usize;
        let mut samples = 0usize;
        let result = py.detach(|| -> Result<(), IngestError> {
            while samples < max_samples.max(1) {
                match self.inner.next_frame()? {
                    None => break,
                    Some(f) => {
                        n_channels = usize::from(f.n_channels);
                        let r = f.row(samples as u64);
                        rows.extend_from_slice(&[
                            r.offset,
                            r.sequence,
                            r.timestamp_ns,
                            r.first_sample,
                            u64::from(r.n_samples),
                            u64::from(r.status),
                            r.missing_before,
                        ]);
                        let start = counts.len();
                        counts.resize(start + f.counts_le.len() / 2, 0);
                        f.copy_counts(&mut counts[start..]);
                        samples += f.info.n_samples as usize;
                    }
                }
            }
            Ok(())
        });
        if let Err(err) = result {
            if rows.is_empty() {
                return Err(FrameError::new_err(format!("{}: {err}", self.path)));
            }
            self.pending = Some(err);
        }
        if rows.is_empty() {
            return Ok(None);
        }
        let f = rows.len() / 7;
        let counts = counts
            .into_pyarray(py)
            .reshape([samples, n_channels.max(1)])?;
        let rows = rows.into_pyarray(py).reshape([f, 7])?;
        Ok(Some((counts, rows)))
    }
}

/// Add the capture and datagram classes and functions to the module.
pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<CaptureWriterPy>()?;
    m.add_class::<CaptureReaderPy>()?;
    m.add_function(wrap_pyfunction!(encode_frame, m)?)?;
    m.add_function(wrap_pyfunction!(decode_frame, m)?)
}
