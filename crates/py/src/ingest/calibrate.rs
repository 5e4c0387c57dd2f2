//! The converter and the calibration: counts to acceleration, and the least-squares fits.

use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use super::{contiguous_u16, layout_to_py, to_py};
use railfbg_ingest::{fit, Calibration, Converter, Stage};

/// (coefficients, rms_nm, (r_min, r_max)).
type PolyFitPy<'py> = (Bound<'py, PyArray1<f64>>, f64, (f64, f64));
/// (S float64[3, 3], rms float64[3]).
type SensitivityFitPy<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>);
/// Counts to Bragg shift, strain or acceleration, built from calibration JSON.
///
/// Named `Converter` in Python (this name keeps it apart from the Rust type it wraps).
#[pyclass(module = "railfbg._core", name = "Converter")]
pub struct ConverterPy {
    inner: Converter,
}

fn stage_from(name: &str) -> PyResult<Stage> {
    match name {
        "shift_nm" => Ok(Stage::ShiftNm),
        "strain" => Ok(Stage::Strain),
        "acceleration" => Ok(Stage::Acceleration),
        other => Err(PyValueError::new_err(format!(
            "stage must be \"shift_nm\", \"strain\" or \"acceleration\", not {other:?}"
        ))),
    }
}

#[pymethods]
impl ConverterPy {
    #[new]
    fn new(calibration_json: &str) -> PyResult<Self> {
        let cal = Calibration::from_json(calibration_json).map_err(to_py)?;
        Ok(Self {
            inner: Converter::new(&cal).map_err(to_py)?,
        })
    }

    /// Photodiode channels per sample.
    #[getter]
    fn n_channels(&self) -> usize {
        self.inner.n_channels()
    }

    /// Gratings.
    #[getter]
    fn n_gratings(&self) -> usize {
        self.inner.n_gratings()
    }

    /// Tri-axial sets.
    #[getter]
    fn n_sets(&self) -> usize {
        self.inner.n_sets()
    }

    /// Convert counts uint16[n, channels] to `stage` ("shift_nm": float64[n, gratings];
    /// "strain", "acceleration": float64[n, 3*sets]). Writes into `out` if given.
    #[pyo3(signature = (counts, stage = "acceleration", out = None))]
    fn run<'py>(
        &mut self,
        py: Python<'py>,
        counts: PyReadonlyArray2<'py, u16>,
        stage: &str,
        out: Option<Bound<'py, PyArray2<f64>>>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let stage = stage_from(stage)?;
        let c = contiguous_u16(&counts, self.inner.n_channels())?;
        let n = counts.shape()[0];
        let cols = self.inner.columns(stage);
        let out = match out {
            Some(o) => o,
            None => PyArray2::<f64>::zeros(py, [n, cols], false),
        };
        {
            let mut w = out
                .try_readwrite()
                .map_err(|e| PyValueError::new_err(format!("out: {e}")))?;
            if w.shape() != [n, cols] {
                return Err(PyValueError::new_err(format!(
                    "out must have shape ({n}, {cols}), not {:?}",
                    w.shape()
                )));
            }
            let dst = w
                .as_slice_mut()
                .map_err(|_| PyValueError::new_err("out must be C-contiguous float64"))?;
            let conv = &mut self.inner;
            py.detach(|| conv.run(c, stage, dst)).map_err(to_py)?;
        }
        Ok(out)
    }

    /// Invalid grating samples per grating: list of dicts with dark, saturated, out_of_range;
    /// and per set the samples whose output is NaN.
    fn counters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let g = PyList::empty(py);
        for c in self.inner.invalid_counts() {
            let e = PyDict::new(py);
            e.set_item("dark", c.dark)?;
            e.set_item("saturated", c.saturated)?;
            e.set_item("out_of_range", c.out_of_range)?;
            g.append(e)?;
        }
        d.set_item("gratings", g)?;
        d.set_item("invalid_samples", self.inner.invalid_samples().to_vec())?;
        d.set_item("samples", self.inner.samples())?;
        Ok(d)
    }

    /// Zero the counters.
    fn reset_counters(&mut self) {
        self.inner.reset_counters();
    }
}

/// Validate calibration JSON; returns it normalised (pretty, defaults filled in).
#[pyfunction]
fn calibration_normalize(calibration_json: &str) -> PyResult<String> {
    let cal = Calibration::from_json(calibration_json).map_err(to_py)?;
    cal.to_json().map_err(to_py)
}

/// The frame layout dict of a calibration.
#[pyfunction]
fn calibration_layout<'py>(
    py: Python<'py>,
    calibration_json: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let cal = Calibration::from_json(calibration_json).map_err(to_py)?;
    layout_to_py(py, &cal.layout().map_err(to_py)?)
}

/// Fit a wavelength polynomial: returns (coefficients lowest first, rms_nm, (r_min, r_max)).
#[pyfunction]
fn fit_polynomial<'py>(
    py: Python<'py>,
    r: PyReadonlyArray1<'py, f64>,
    shift_nm: PyReadonlyArray1<'py, f64>,
    degree: usize,
) -> PyResult<PolyFitPy<'py>> {
    let r = r
        .as_slice()
        .map_err(|_| PyValueError::new_err("r must be contiguous"))?;
    let y = shift_nm
        .as_slice()
        .map_err(|_| PyValueError::new_err("shift_nm must be contiguous"))?;
    let f = py
        .detach(|| fit::fit_polynomial(r, y, degree))
        .map_err(to_py)?;
    Ok((
        f.coefficients.into_pyarray(py),
        f.rms_nm,
        (f.ratio_range[0], f.ratio_range[1]),
    ))
}

/// Fit a sensitivity matrix from acceleration float64[n, 3] (m/s^2) and strain float64[n, 3]
/// (microstrain): returns (S float64[3, 3] microstrain per m/s^2, rms float64[3] microstrain).
#[pyfunction]
fn fit_sensitivity<'py>(
    py: Python<'py>,
    accel: PyReadonlyArray2<'py, f64>,
    strain_microstrain: PyReadonlyArray2<'py, f64>,
) -> PyResult<SensitivityFitPy<'py>> {
    if accel.shape()[1] != 3 || strain_microstrain.shape()[1] != 3 {
        return Err(PyValueError::new_err("accel and strain must be (n, 3)"));
    }
    let a = accel
        .as_slice()
        .map_err(|_| PyValueError::new_err("accel must be C-contiguous"))?;
    let e = strain_microstrain
        .as_slice()
        .map_err(|_| PyValueError::new_err("strain must be C-contiguous"))?;
    let f = py.detach(|| fit::fit_sensitivity(a, e)).map_err(to_py)?;
    let s: Vec<f64> = f.sensitivity.iter().flatten().copied().collect();
    Ok((
        s.into_pyarray(py).reshape([3, 3])?,
        f.rms_microstrain.to_vec().into_pyarray(py),
    ))
}

/// Add the converter, calibration and fit functions to the module.
pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<ConverterPy>()?;
    m.add_function(wrap_pyfunction!(calibration_normalize, m)?)?;
    m.add_function(wrap_pyfunction!(calibration_layout, m)?)?;
    m.add_function(wrap_pyfunction!(fit_polynomial, m)?)?;
    m.add_function(wrap_pyfunction!(fit_sensitivity, m)?)
}
