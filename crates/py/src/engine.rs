//! Bindings for railfbg-engine: `Engine` (the threaded real-time chain) and `Recorder` (live
//! stream -> capture) in `railfbg._core`, wrapped with dataclasses by `railfbg.edge.engine`.
//!
//! Every blocking call (start, waiting for a block, stop) releases the GIL. The engine lives in a
//! mutex that is only taken with the GIL released, so a thread waiting for a block never holds
//! up another that reads the counters (they come from a lock-free handle) or stops the engine.

use std::sync::Mutex;
use std::time::Duration;

use numpy::ndarray::{Array2, Array3};
use numpy::IntoPyArray;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use railfbg_engine::{
    ChainConfig, Counters, Engine as RsEngine, EngineConfig, EngineError as RsError, EngineHandle,
    EngineInfo, FeatureBlock, MalformedCause, Next, Pace, Recorder as RsRecorder, RecorderConfig,
    Source,
};
use railfbg_ingest::Calibration;

use crate::errors::{engine_err as to_py, ingest_err_in, EndOfStream, EngineError};

fn poisoned() -> PyErr {
    EngineError::new_err("engine state poisoned by an earlier panic")
}

fn counters_to_py<'py>(py: Python<'py>, c: &Counters) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("datagrams", c.datagrams)?;
    d.set_item("bytes", c.bytes)?;
    d.set_item("frames", c.frames)?;
    d.set_item("samples", c.samples)?;
    let m = PyDict::new(py);
    for cause in MalformedCause::ALL {
        m.set_item(cause.name(), c.malformed_of(cause))?;
    }
    d.set_item("malformed", m)?;
    d.set_item("last_error", c.last_error.as_str())?;
    d.set_item("gaps", c.gaps)?;
    d.set_item("gap_datagrams", c.gap_datagrams)?;
    d.set_item("gap_samples", c.gap_samples)?;
    d.set_item("restarts", c.restarts)?;
    d.set_item("reordered", c.reordered)?;
    d.set_item("duplicates", c.duplicates)?;
    d.set_item("late", c.late)?;
    let inv = PyDict::new(py);
    inv.set_item("dark", c.invalid_dark)?;
    inv.set_item("saturated", c.invalid_saturated)?;
    inv.set_item("out_of_range", c.invalid_out_of_range)?;
    d.set_item("invalid", inv)?;
    d.set_item("invalid_samples", c.invalid_samples)?;
    d.set_item("ring_overrun_samples", c.ring_overrun_samples)?;
    d.set_item("queue_drops", c.queue_drops)?;
    d.set_item("blocks", c.blocks)?;
    d.set_item("frames_written", c.frames_written)?;
    d.set_item("socket_buffer_bytes", c.socket_buffer_bytes)?;
    let cpu = |ns: u64| c.cpu_measured.then_some(ns);
    d.set_item("cpu_acquire_ns", cpu(c.cpu_acquire_ns))?;
    d.set_item("cpu_dsp_ns", cpu(c.cpu_dsp_ns))?;
    d.set_item("thread_error", c.thread_error.as_str())?;
    Ok(d)
}

fn info_to_py<'py>(py: Python<'py>, i: &EngineInfo) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("fs_in", i.fs_in)?;
    d.set_item("fs_out", i.fs_out)?;
    d.set_item("columns", i.columns)?;
    d.set_item("n_channels", i.n_channels)?;
    d.set_item("levels", i.levels)?;
    d.set_item("block_samples", i.block_samples)?;
    d.set_item("decimator_delay", i.decimator_delay)?;
    d.set_item("cascade_delays", i.cascade_delays.clone())?;
    d.set_item("thresholds", i.thresholds.clone())?;
    d.set_item("input_scale", i.input_scale)?;
    d.set_item("local_addr", i.local_addr.map(|a| a.to_string()))?;
    Ok(d)
}

/// (index, t0_ns, first_sample, acceleration[n, cols], details[cols, levels, n],
/// thresholded[cols, levels, n], valid[n, cols]).
fn block_to_py<'py>(py: Python<'py>, b: &FeatureBlock) -> PyResult<Bound<'py, PyTuple>> {
    let (n, c, l) = (b.len, b.columns, b.levels);
    let shape_err = |e: numpy::ndarray::ShapeError| PyValueError::new_err(e.to_string());
    let acc = Array2::from_shape_vec((n, c), b.acceleration.clone()).map_err(shape_err)?;
    let det = Array3::from_shape_vec((c, l, n), b.details.clone()).map_err(shape_err)?;
    let thr = Array3::from_shape_vec((c, l, n), b.thresholded.clone()).map_err(shape_err)?;
    let valid = Array2::from_shape_vec((n, c), b.valid.clone()).map_err(shape_err)?;
    (
        b.index,
        b.t0_ns,
        b.first_sample,
        acc.into_pyarray(py),
        det.into_pyarray(py),
        thr.into_pyarray(py),
        valid.into_pyarray(py),
    )
        .into_pyobject(py)
}

fn timeout(timeout_s: f64) -> PyResult<Duration> {
    if !(timeout_s.is_finite() && timeout_s >= 0.0) {
        return Err(PyValueError::new_err(format!(
            "timeout_s must be a finite number of seconds >= 0, got {timeout_s}"
        )));
    }
    Ok(Duration::from_secs_f64(timeout_s.min(86_400.0)))
}

/// The threaded real-time chain (see railfbg.edge.engine.Engine).
#[pyclass(module = "railfbg._core")]
pub struct Engine {
    inner: Mutex<RsEngine>,
    handle: EngineHandle,
    info: EngineInfo,
}

#[pymethods]
impl Engine {
    #[new]
    #[pyo3(signature = (source, calibration_json, pace = "max", fs_out = 1e3,
        block_samples = 100, wavelet = "db3", levels = 4, thresholds = None, input_scale = 1.0,
        queue_blocks = 64, jitter_datagrams = 16, ring_samples = None, recv_buffer_bytes = None,
        max_gap_samples = None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        source: &str,
        calibration_json: &str,
        pace: &str,
        fs_out: f64,
        block_samples: usize,
        wavelet: &str,
        levels: usize,
        thresholds: Option<Vec<f64>>,
        input_scale: f64,
        queue_blocks: usize,
        jitter_datagrams: usize,
        ring_samples: Option<usize>,
        recv_buffer_bytes: Option<usize>,
        max_gap_samples: Option<u64>,
    ) -> PyResult<Self> {
        let cal = Calibration::from_json(calibration_json)
            .map_err(|e| ingest_err_in("calibration", e))?;
        let mut cfg = EngineConfig::new(Source::parse(source).map_err(to_py)?, cal);
        cfg.pace = Pace::parse(pace).map_err(to_py)?;
        cfg.chain = ChainConfig {
            fs_out,
            wavelet: wavelet.to_string(),
            levels,
            thresholds,
            input_scale,
        };
        cfg.block_samples = block_samples;
        cfg.queue_blocks = queue_blocks;
        cfg.jitter_datagrams = jitter_datagrams;
        if let Some(r) = ring_samples {
            cfg.ring_samples = r;
        }
        if let Some(r) = recv_buffer_bytes {
            cfg.recv_buffer_bytes = r;
        }
        if let Some(g) = max_gap_samples {
            cfg.max_gap_samples = g;
        }
        let engine = py.detach(|| RsEngine::start(cfg)).map_err(to_py)?;
        Ok(Self {
            handle: engine.handle(),
            info: engine.info().clone(),
            inner: Mutex::new(engine),
        })
    }

    /// The next block as a tuple ``(index, t0_ns, first_sample, acceleration, details,
    /// thresholded, valid)``, or None if none came within ``timeout_s`` seconds. Raises
    /// ``EndOfStream`` once the stream has ended and every block has been handed out (the
    /// threads are joined by then), or ``EngineError`` if a thread failed.
    #[pyo3(signature = (timeout_s = 0.5))]
    fn next_block<'py>(
        &self,
        py: Python<'py>,
        timeout_s: f64,
    ) -> PyResult<Option<Bound<'py, PyTuple>>> {
        let t = timeout(timeout_s)?;
        let inner = &self.inner;
        let got = py.detach(|| -> Result<Next, Option<RsError>> {
            let mut g = inner.lock().map_err(|_| None)?;
            g.next_block(t).map_err(Some)
        });
        match got {
            Ok(Next::Block(b)) => {
                let out = block_to_py(py, &b)?;
                if let Ok(g) = self.inner.try_lock() {
                    g.recycle(b);
                }
                Ok(Some(out))
            }
            Ok(Next::Timeout) => Ok(None),
            Ok(Next::End) => Err(EndOfStream::new_err("end of stream")),
            Err(Some(e)) => Err(to_py(e)),
            Err(None) => Err(poisoned()),
        }
    }

    /// Every counter, as a dict (see railfbg.edge.engine.EngineCounters).
    fn counters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        counters_to_py(py, &self.handle.counters())
    }

    /// Figures fixed at start: rates, columns, levels, block size, delays, thresholds, address.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        info_to_py(py, &self.info)
    }

    /// Stop reading, deliver the last partial block, join the threads (blocks already queued
    /// can still be read with next_block until EndOfStream).
    fn stop(&self, py: Python<'_>) -> PyResult<()> {
        self.handle.request_stop();
        let inner = &self.inner;
        py.detach(|| -> Result<(), Option<RsError>> {
            let mut g = inner.lock().map_err(|_| None)?;
            g.stop().map_err(Some)
        })
        .map_err(|e| e.map_or_else(poisoned, to_py))
    }

    /// Whether the engine's threads are still running.
    #[getter]
    fn running(&self, py: Python<'_>) -> PyResult<bool> {
        let inner = &self.inner;
        py.detach(|| inner.lock().map(|g| g.running()).ok())
            .ok_or_else(poisoned)
    }

    fn __enter__(slf: Py<Self>) -> Py<Self> {
        slf
    }

    #[pyo3(signature = (*_args))]
    fn __exit__(&self, py: Python<'_>, _args: &Bound<'_, PyTuple>) -> PyResult<bool> {
        self.stop(py)?;
        Ok(false)
    }
}

/// Live UDP stream -> capture file (see railfbg.edge.recording).
#[pyclass(module = "railfbg._core")]
pub struct Recorder {
    inner: Mutex<RsRecorder>,
    handle: EngineHandle,
    addr: Option<String>,
}

#[pymethods]
impl Recorder {
    #[new]
    #[pyo3(signature = (source, path, jitter_datagrams = 16, queue_datagrams = 4096,
        recv_buffer_bytes = 32 << 20))]
    fn new(
        py: Python<'_>,
        source: &str,
        path: std::path::PathBuf,
        jitter_datagrams: usize,
        queue_datagrams: usize,
        recv_buffer_bytes: usize,
    ) -> PyResult<Self> {
        let addr = match Source::parse(source).map_err(to_py)? {
            Source::Udp(a) => a,
            Source::Capture(_) => {
                return Err(PyValueError::new_err(format!(
                    "record needs a udp://host:port source, not {source:?}"
                )))
            }
        };
        let mut cfg = RecorderConfig::new(addr, path);
        cfg.jitter_datagrams = jitter_datagrams;
        cfg.queue_datagrams = queue_datagrams;
        cfg.recv_buffer_bytes = recv_buffer_bytes;
        let r = py.detach(|| RsRecorder::start(cfg)).map_err(to_py)?;
        Ok(Self {
            handle: r.handle(),
            addr: r.local_addr().map(|a| a.to_string()),
            inner: Mutex::new(r),
        })
    }

    /// The bound address, ``host:port``.
    #[getter]
    fn local_addr(&self) -> Option<String> {
        self.addr.clone()
    }

    /// Every counter, as a dict.
    fn counters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        counters_to_py(py, &self.handle.counters())
    }

    /// Stop, write what is queued, close the file; returns the final counters.
    fn stop<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.handle.request_stop();
        let inner = &self.inner;
        let c = py
            .detach(|| -> Result<Counters, Option<RsError>> {
                let mut g = inner.lock().map_err(|_| None)?;
                g.stop().map_err(Some)
            })
            .map_err(|e| e.map_or_else(poisoned, to_py))?;
        counters_to_py(py, &c)
    }
}

/// Add the engine classes to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Engine>()?;
    m.add_class::<Recorder>()?;
    Ok(())
}
