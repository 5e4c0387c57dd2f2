//! Bindings for railfbg-decimate, railfbg-wavelet and railfbg-ring: `Decimator`,
//! `WaveletCascade`, `WaveletPyramid`, `RingBuffer`, and the engine crate's thread-free
//! ingest -> decimate -> cascade `Chain`, in `railfbg._core` (re-exported, with dataclass
//! results, by `railfbg.dsp`).
//!
//! Input arrays must be 1-D float64 (any strides); anything else is a `TypeError` or `ValueError`
//! naming the argument, its dtype and shape. The GIL is released around the DSP work.

use numpy::ndarray::Array2;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArrayDescrMethods, PyArrayMethods, PyReadonlyArray1,
    PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyList;

use crate::errors::{engine_err, ingest_err_in, value_err};

use numpy::PyReadonlyArray2;
use railfbg_decimate::{DecimateError, Decimator as RsDecimator};
use railfbg_engine::{Chain as RsChain, ChainConfig, ChainOutput};
use railfbg_ingest::Calibration;
use railfbg_ring::{ring, Consumer, Producer, RingError};
use railfbg_wavelet::{Cascade, Pyramid, PyramidOutput, SigmoidParams, Wavelet, WaveletError};

fn dec_err(e: DecimateError) -> PyErr {
    value_err(e)
}

fn wav_err(e: WaveletError) -> PyErr {
    value_err(e)
}

fn ring_err(e: RingError) -> PyErr {
    value_err(e)
}

/// `x` as a read-only 1-D float64 array, with a clear error for the wrong type or shape.
fn readonly<'py>(x: &Bound<'py, PyAny>, name: &str) -> PyResult<PyReadonlyArray1<'py, f64>> {
    let arr = x.cast::<PyUntypedArray>().map_err(|_| {
        PyTypeError::new_err(format!(
            "{name} must be a numpy float64 array of shape (n,), got {}",
            x.get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_else(|_| "an unknown type".into())
        ))
    })?;
    let dtype = arr.dtype();
    if !dtype.is_equiv_to(&numpy::dtype::<f64>(x.py())) {
        return Err(PyTypeError::new_err(format!(
            "{name} must have dtype float64, got {} (convert with np.asarray({name}, dtype=np.float64))",
            dtype.str()?
        )));
    }
    if arr.ndim() != 1 {
        return Err(PyValueError::new_err(format!(
            "{name} must be 1-D (n,), got shape {:?}",
            arr.shape()
        )));
    }
    let typed = arr
        .cast::<PyArray1<f64>>()
        .map_err(|e| PyTypeError::new_err(format!("{name}: {e}")))?;
    Ok(typed.try_readonly()?)
}

/// The samples of `ro` without a copy when contiguous, else copied into `owned`.
fn as_samples<'a>(ro: &'a PyReadonlyArray1<'_, f64>, owned: &'a mut Vec<f64>) -> &'a [f64] {
    match ro.as_slice() {
        Ok(s) => s,
        Err(_) => {
            *owned = ro.as_array().iter().copied().collect();
            owned
        }
    }
}

/// Multi-stage polyphase FIR decimator, `fs_in -> fs_out` in Hz (see railfbg.dsp.Decimator).
#[pyclass(module = "railfbg._core")]
pub struct Decimator {
    inner: RsDecimator,
}

#[pymethods]
impl Decimator {
    #[new]
    #[pyo3(signature = (fs_in, fs_out))]
    fn new(fs_in: f64, fs_out: f64) -> PyResult<Self> {
        Ok(Self {
            inner: RsDecimator::new(fs_in, fs_out).map_err(dec_err)?,
        })
    }

    /// A decimator running the given ``(up, down, taps)`` stages (taps at the upsampled rate).
    #[staticmethod]
    fn from_stages(fs_in: f64, stages: Vec<(usize, usize, Vec<f64>)>) -> PyResult<Self> {
        Ok(Self {
            inner: RsDecimator::with_stages(fs_in, stages).map_err(dec_err)?,
        })
    }

    /// Decimates a block of samples; returns the new output samples.
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let ro = readonly(x, "x")?;
        let mut owned = Vec::new();
        let x = as_samples(&ro, &mut owned);
        let inner = &mut self.inner;
        let out = py.detach(|| {
            let mut out = vec![0.0; inner.output_len(x.len())];
            inner.process(x, &mut out).map(|m| {
                out.truncate(m);
                out
            })
        });
        Ok(out.map_err(dec_err)?.into_pyarray(py))
    }

    /// Output samples the next ``n`` input samples will produce.
    fn output_len(&self, n: usize) -> usize {
        self.inner.output_len(n)
    }

    /// Back to the state of a new decimator.
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Group delay, in output samples.
    #[getter]
    fn delay(&self) -> f64 {
        self.inner.delay()
    }

    /// Input rate, Hz.
    #[getter]
    fn fs_in(&self) -> f64 {
        self.inner.fs_in()
    }

    /// Output rate, Hz.
    #[getter]
    fn fs_out(&self) -> f64 {
        self.inner.fs_out()
    }

    /// Non-finite input samples replaced so far.
    #[getter]
    fn replaced(&self) -> u64 {
        self.inner.replaced()
    }

    /// The stages as ``(up, down, taps)``, in order.
    #[getter]
    fn stages<'py>(&self, py: Python<'py>) -> Vec<(usize, usize, Bound<'py, PyArray1<f64>>)> {
        self.inner
            .stages()
            .iter()
            .map(|s| (s.up(), s.down(), s.taps().to_vec().into_pyarray(py)))
            .collect()
    }

    fn __repr__(&self) -> String {
        format!(
            "Decimator(fs_in={}, fs_out={})",
            self.inner.fs_in(),
            self.inner.fs_out()
        )
    }
}

/// One set of cascade result arrays: details, thresholded (float64[levels, n]) and replaced
/// (bool[n]).
type CascadeArrays = (Py<PyArray2<f64>>, Py<PyArray2<f64>>, Py<PyArray1<bool>>);

/// Result sets the cascade keeps for reuse: enough that a consumer holding on to the last block
/// while it asks for the next (`last = c.process(x)`) still finds a free one.
const CASCADE_POOL: usize = 3;

/// Whether the only reference to `obj` is `obj` itself.
fn sole_owner<T>(_py: Python<'_>, obj: &Py<T>) -> bool {
    // SAFETY: `obj` is a live object (we hold a strong reference to it) and the thread is
    // attached to the interpreter (`_py`), which is all `Py_REFCNT` needs.
    unsafe { pyo3::ffi::Py_REFCNT(obj.as_ptr()) == 1 }
}

/// `arr` as a writeable C-contiguous float64 array of `shape`, named `name` in errors.
fn writeable_f64<'py>(
    arr: &Bound<'py, PyAny>,
    name: &str,
    shape: [usize; 2],
) -> PyResult<numpy::PyReadwriteArray2<'py, f64>> {
    let typed = arr.cast::<PyArray2<f64>>().map_err(|_| {
        PyTypeError::new_err(format!(
            "{name} must be a float64 numpy array of shape ({}, {})",
            shape[0], shape[1]
        ))
    })?;
    if typed.shape() != shape {
        return Err(PyValueError::new_err(format!(
            "{name} has shape {:?}, expected ({}, {})",
            typed.shape(),
            shape[0],
            shape[1]
        )));
    }
    let rw = typed.try_readwrite().map_err(|e| {
        PyValueError::new_err(format!(
            "{name} must be writeable and not shared with another argument: {e}"
        ))
    })?;
    if !typed.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name} must be C-contiguous (np.ascontiguousarray)"
        )));
    }
    Ok(rw)
}

/// Streaming undecimated wavelet cascade with hard thresholds (see railfbg.dsp.WaveletCascade).
#[pyclass(module = "railfbg._core")]
pub struct WaveletCascade {
    inner: Cascade,
    /// Result arrays handed out before, reused once nothing but this pool refers to them.
    pool: Vec<CascadeArrays>,
}

impl WaveletCascade {
    /// A set of result arrays for `n` columns: a pooled one nobody else holds a reference to
    /// (so no Python object, view or buffer can see it change), else a new one, kept in the pool.
    fn arrays(&mut self, py: Python<'_>, n: usize) -> CascadeArrays {
        let levels = self.inner.levels();
        let free = self.pool.iter().position(|(d, t, r)| {
            // Views and buffer exports hold a reference to their base array, so a count of
            // one (the pool's) means nothing outside can observe a write.
            sole_owner(py, d)
                && sole_owner(py, t)
                && sole_owner(py, r)
                && d.bind(py).shape() == [levels, n]
        });
        if let Some(i) = free {
            let (d, t, r) = &self.pool[i];
            return (d.clone_ref(py), t.clone_ref(py), r.clone_ref(py));
        }
        let set: CascadeArrays = (
            PyArray2::<f64>::zeros(py, [levels, n], false).unbind(),
            PyArray2::<f64>::zeros(py, [levels, n], false).unbind(),
            PyArray1::<bool>::zeros(py, n, false).unbind(),
        );
        if self.pool.len() >= CASCADE_POOL {
            self.pool.remove(0);
        }
        self.pool.push((
            set.0.clone_ref(py),
            set.1.clone_ref(py),
            set.2.clone_ref(py),
        ));
        set
    }

    /// Runs `x` into the given arrays (checked for dtype, shape, contiguity, writeability).
    fn run_into<'py>(
        &mut self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        details: &Bound<'py, PyAny>,
        thresholded: &Bound<'py, PyAny>,
        replaced: &Bound<'py, PyAny>,
    ) -> PyResult<()> {
        let ro = readonly(x, "x")?;
        let mut owned = Vec::new();
        let x = as_samples(&ro, &mut owned);
        let shape = [self.inner.levels(), x.len()];
        let mut d = writeable_f64(details, "details", shape)?;
        let mut t = writeable_f64(thresholded, "thresholded", shape)?;
        let r_typed = replaced.cast::<PyArray1<bool>>().map_err(|_| {
            PyTypeError::new_err(format!(
                "replaced must be a bool numpy array of shape ({},)",
                x.len()
            ))
        })?;
        if r_typed.shape() != [x.len()] {
            return Err(PyValueError::new_err(format!(
                "replaced has shape {:?}, expected ({},)",
                r_typed.shape(),
                x.len()
            )));
        }
        let mut r = r_typed.try_readwrite().map_err(|e| {
            PyValueError::new_err(format!("replaced must be writeable and not shared: {e}"))
        })?;
        let not_contiguous = |what: &str| {
            PyValueError::new_err(format!(
                "{what} must be C-contiguous (np.ascontiguousarray)"
            ))
        };
        let d = d.as_slice_mut().map_err(|_| not_contiguous("details"))?;
        let t = t
            .as_slice_mut()
            .map_err(|_| not_contiguous("thresholded"))?;
        let r = r.as_slice_mut().map_err(|_| not_contiguous("replaced"))?;
        let inner = &mut self.inner;
        py.detach(|| inner.process(x, d, t, r)).map_err(wav_err)
    }
}

#[pymethods]
impl WaveletCascade {
    #[new]
    #[pyo3(signature = (wavelet = "db3", levels = 4, thresholds = None))]
    fn new(wavelet: &str, levels: usize, thresholds: Option<Vec<f64>>) -> PyResult<Self> {
        Ok(Self {
            inner: Cascade::new(wavelet, levels, thresholds.as_deref()).map_err(wav_err)?,
            pool: Vec::new(),
        })
    }

    /// Runs a block; returns ``(details, thresholded, replaced)``: float64[levels, n] twice and
    /// bool[n]. The arrays are reused from earlier calls only when nothing else refers to them.
    #[allow(clippy::type_complexity)]
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray1<bool>>,
    )> {
        let n = readonly(x, "x")?.len();
        let (d, t, r) = self.arrays(py, n);
        let (d, t, r) = (d.into_bound(py), t.into_bound(py), r.into_bound(py));
        self.run_into(py, x, d.as_any(), t.as_any(), r.as_any())?;
        Ok((d, t, r))
    }

    /// Runs a block into caller-owned arrays: ``details`` and ``thresholded`` C-contiguous
    /// float64[levels, n], ``replaced`` bool[n], all writeable.
    fn process_into<'py>(
        &mut self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        details: &Bound<'py, PyAny>,
        thresholded: &Bound<'py, PyAny>,
        replaced: &Bound<'py, PyAny>,
    ) -> PyResult<()> {
        self.run_into(py, x, details, thresholded, replaced)
    }

    /// Back to the state of a new cascade.
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Wavelet name.
    #[getter]
    fn wavelet(&self) -> String {
        self.inner.wavelet().name().to_string()
    }

    /// Number of levels.
    #[getter]
    fn levels(&self) -> usize {
        self.inner.levels()
    }

    /// Threshold per level, in the input's unit.
    #[getter]
    fn thresholds(&self) -> Vec<f64> {
        self.inner.thresholds().to_vec()
    }

    /// Delay of each level against pywt.swt, in samples.
    #[getter]
    fn delays(&self) -> Vec<usize> {
        self.inner.delays()
    }

    /// Warm-up of each level (samples until the zero initial history is gone).
    #[getter]
    fn warmup(&self) -> Vec<usize> {
        self.inner.warmup()
    }

    /// Non-finite input samples replaced so far.
    #[getter]
    fn replaced(&self) -> u64 {
        self.inner.replaced()
    }
}

/// Streaming decimated wavelet pyramid (see railfbg.dsp.WaveletPyramid).
#[pyclass(module = "railfbg._core")]
pub struct WaveletPyramid {
    inner: Pyramid,
    out: PyramidOutput,
}

#[pymethods]
impl WaveletPyramid {
    #[new]
    #[pyo3(signature = (wavelet = "db3", levels = 4))]
    fn new(wavelet: &str, levels: usize) -> PyResult<Self> {
        Ok(Self {
            inner: Pyramid::new(wavelet, levels).map_err(wav_err)?,
            out: PyramidOutput::default(),
        })
    }

    /// Runs a block; returns ``(details, approx)``: a list of the new level-1..J detail
    /// coefficients and the new level-J approximation coefficients.
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyList>, Bound<'py, PyArray1<f64>>)> {
        let ro = readonly(x, "x")?;
        let mut owned = Vec::new();
        let x = as_samples(&ro, &mut owned);
        let (inner, out) = (&mut self.inner, &mut self.out);
        py.detach(|| {
            for v in &mut out.details {
                v.clear();
            }
            out.approx.clear();
            inner.process(x, out);
        });
        let details = PyList::empty(py);
        for d in &self.out.details {
            details.append(PyArray1::from_slice(py, d))?;
        }
        Ok((details, PyArray1::from_slice(py, &self.out.approx)))
    }

    /// Back to the state of a new pyramid.
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Non-finite input samples replaced so far.
    #[getter]
    fn replaced(&self) -> u64 {
        self.inner.replaced()
    }
}

/// A float64 single-producer single-consumer ring with both halves in one object, for tests and
/// for moving blocks between Python stages (the threads of the Rust engine hold the halves
/// apart).
#[pyclass(module = "railfbg._core")]
pub struct RingBuffer {
    producer: Producer<f64>,
    consumer: Consumer<f64>,
}

#[pymethods]
impl RingBuffer {
    #[new]
    fn new(capacity: usize) -> PyResult<Self> {
        let (producer, consumer) = ring(capacity).map_err(ring_err)?;
        Ok(Self { producer, consumer })
    }

    /// Writes as much of ``x`` as fits; returns ``(written, dropped)``; dropped samples are
    /// added to ``overruns``.
    fn push(&mut self, x: &Bound<'_, PyAny>) -> PyResult<(usize, usize)> {
        let ro = readonly(x, "x")?;
        let mut owned = Vec::new();
        let x = as_samples(&ro, &mut owned);
        let p = self.producer.push_slice(x);
        Ok((p.written, p.dropped))
    }

    /// Reads up to ``max_items`` samples (all there are when None).
    #[pyo3(signature = (max_items = None))]
    fn pop<'py>(&mut self, py: Python<'py>, max_items: Option<usize>) -> Bound<'py, PyArray1<f64>> {
        let n = max_items.unwrap_or(usize::MAX).min(self.consumer.slots());
        let mut out = vec![0.0; n];
        let got = self.consumer.pop_slice(&mut out);
        out.truncate(got);
        out.into_pyarray(py)
    }

    /// Capacity, in samples.
    #[getter]
    fn capacity(&self) -> usize {
        self.producer.capacity()
    }

    /// Samples that could not be placed so far.
    #[getter]
    fn overruns(&self) -> u64 {
        self.producer.overruns()
    }

    fn __len__(&mut self) -> usize {
        self.consumer.slots()
    }
}

/// ingest -> decimate -> input scale -> cascade on one acceleration column, in one call with
/// the GIL released (see railfbg.dsp.Chain): the engine crate's `Chain`, the one the engine's
/// DSP thread runs, on one column; this only converts arrays and errors.
#[pyclass(module = "railfbg._core")]
pub struct Chain {
    inner: RsChain,
    out: ChainOutput,
}

#[pymethods]
impl Chain {
    #[new]
    #[pyo3(signature = (calibration_json, column, fs_out = 1e3, wavelet = "db3", levels = 4,
        thresholds = None, input_scale = 1.0))]
    fn new(
        calibration_json: &str,
        column: usize,
        fs_out: f64,
        wavelet: &str,
        levels: usize,
        thresholds: Option<Vec<f64>>,
        input_scale: f64,
    ) -> PyResult<Self> {
        let cal = Calibration::from_json(calibration_json)
            .map_err(|e| ingest_err_in("calibration", e))?;
        let config = ChainConfig {
            fs_out,
            wavelet: wavelet.to_string(),
            levels,
            thresholds,
            input_scale,
        };
        Ok(Self {
            inner: RsChain::new(&cal, Some(&[column]), &config).map_err(engine_err)?,
            out: ChainOutput::default(),
        })
    }

    /// Runs counts uint16[n, channels]; returns ``(acceleration, details, thresholded,
    /// replaced)``: the decimated column (m/s^2, float64[m]) and the cascade's outputs for
    /// ``acceleration * input_scale`` (float64[levels, m] twice, bool[m]).
    #[allow(clippy::type_complexity)]
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        counts: PyReadonlyArray2<'py, u16>,
    ) -> PyResult<(
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray1<bool>>,
    )> {
        let channels = self.inner.converter().n_channels();
        let shape = counts.shape();
        if shape[1] != channels {
            return Err(PyValueError::new_err(format!(
                "counts has shape {shape:?}, expected (n, {channels})"
            )));
        }
        let c = counts.as_slice().map_err(|_| {
            PyValueError::new_err("counts must be C-contiguous uint16 (np.ascontiguousarray)")
        })?;
        let (inner, out) = (&mut self.inner, &mut self.out);
        let m = py.detach(|| inner.process(c, out)).map_err(engine_err)?;
        let levels = self.inner.levels();
        let shape2 = |v: &[f64]| {
            Array2::from_shape_vec((levels, m), v[..levels * m].to_vec())
                .map_err(|e| PyValueError::new_err(e.to_string()))
        };
        let o = &self.out;
        Ok((
            PyArray1::from_slice(py, &o.acceleration[0][..m]),
            shape2(&o.details[0])?.into_pyarray(py),
            shape2(&o.thresholded[0])?.into_pyarray(py),
            PyArray1::from_slice(py, &o.replaced[0][..m]),
        ))
    }

    /// Back to the state of a new chain (decimator and cascade history; ingest counters).
    fn reset(&mut self) {
        self.inner.reset();
        self.inner.reset_counters();
    }

    /// Group delay of the decimator, in output samples.
    #[getter]
    fn decimator_delay(&self) -> f64 {
        self.inner.decimator_delay()
    }

    /// Per level, the cascade's delay against pywt.swt, in output samples.
    #[getter]
    fn delays(&self) -> Vec<usize> {
        self.inner.cascade_delays()
    }

    /// Input rate, Hz (the calibration's).
    #[getter]
    fn fs_in(&self) -> f64 {
        self.inner.fs_in()
    }

    /// Decimated rate, Hz.
    #[getter]
    fn fs_out(&self) -> f64 {
        self.inner.fs_out()
    }

    /// Factor from m/s^2 to the cascade's input unit.
    #[getter]
    fn input_scale(&self) -> f64 {
        self.inner.input_scale()
    }

    /// Samples the decimator held because the converter gave NaN (an invalid sample).
    #[getter]
    fn replaced(&self) -> u64 {
        self.inner.replaced()
    }

    /// Input samples converted so far.
    #[getter]
    fn samples(&self) -> u64 {
        self.inner.converter().samples()
    }
}

/// ``T(j) = p / (a + exp(-m j))`` for ``j = 1..levels`` (the paper's eq. 18).
#[pyfunction]
#[pyo3(signature = (levels, p = SigmoidParams::PAPER.p, a = SigmoidParams::PAPER.a, m = SigmoidParams::PAPER.m))]
fn sigmoid_thresholds(levels: usize, p: f64, a: f64, m: f64) -> Vec<f64> {
    railfbg_wavelet::sigmoid_thresholds(levels, SigmoidParams { p, a, m })
}

/// ``(dec_lo, dec_hi)`` of a wavelet this crate has, as pywt.Wavelet gives them.
#[pyfunction]
fn wavelet_filters(name: &str) -> PyResult<(Vec<f64>, Vec<f64>)> {
    let w = Wavelet::by_name(name).map_err(wav_err)?;
    Ok((w.dec_lo().to_vec(), w.dec_hi().to_vec()))
}

/// Add the DSP classes and functions to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Decimator>()?;
    m.add_class::<WaveletCascade>()?;
    m.add_class::<WaveletPyramid>()?;
    m.add_class::<RingBuffer>()?;
    m.add_class::<Chain>()?;
    m.add_function(wrap_pyfunction!(sigmoid_thresholds, m)?)?;
    m.add_function(wrap_pyfunction!(wavelet_filters, m)?)?;
    Ok(())
}
