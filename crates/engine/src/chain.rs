//! The thread-free chain: counts -> acceleration -> decimate -> input scale -> wavelet cascade.
//!
//! One [`Chain`] holds the converter and, per acceleration column it runs, one decimator and one
//! cascade. The engine's DSP thread runs one over every column (adding gap fill and validity
//! around it); `railfbg._core.Chain` runs one over a single column from Python. Both therefore
//! compute the same numbers by the same code.
//!
//! The input scale is applied to the decimated acceleration before the cascade only, as
//! `x * input_scale` in f64: [`ChainOutput::acceleration`] stays m/s^2, and the details are those
//! of a cascade run on `acceleration * input_scale` (bit for bit: the multiplication is the
//! same one a caller would do). A detector trained on scaled acceleration is served this way.
//!
//! State lives inside the object (the decimators' and cascades' histories), as
//! liquid-dsp's `firdecim` keeps it; every call gives the same output for any split of the input.

use railfbg_decimate::Decimator;
use railfbg_ingest::{Calibration, Converter, Stage};
use railfbg_wavelet::Cascade;

use crate::error::{EngineError, Result};

/// What a [`Chain`] computes after the converter (the calibration gives the input rate).
#[derive(Clone, Debug, PartialEq)]
pub struct ChainConfig {
    /// Decimated rate, Hz.
    pub fs_out: f64,
    /// Wavelet name (see `railfbg_wavelet::Wavelet::by_name`).
    pub wavelet: String,
    /// Cascade levels.
    pub levels: usize,
    /// Hard thresholds per level in the cascade input's unit (acceleration times
    /// `input_scale`); `None` = the paper's sigmoid.
    pub thresholds: Option<Vec<f64>>,
    /// Factor from m/s^2 to the cascade's input unit (1 = the cascade sees m/s^2).
    pub input_scale: f64,
}

impl Default for ChainConfig {
    /// 1 kHz, db3, 4 levels, the paper's thresholds, no scaling.
    fn default() -> Self {
        Self {
            fs_out: 1e3,
            wavelet: "db3".into(),
            levels: 4,
            thresholds: None,
            input_scale: 1.0,
        }
    }
}

/// The outputs of one call, per column the chain runs (in the chain's column order).
///
/// The buffers grow to the largest call seen and are reused; only the first [`len`](Self::len)
/// samples (times `levels` for the cascade outputs) of each belong to the last call.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ChainOutput {
    /// Output samples of the last call.
    pub len: usize,
    /// Decimated acceleration, m/s^2, per column.
    pub acceleration: Vec<Vec<f64>>,
    /// Cascade details of `acceleration * input_scale`, per column `[levels, len]` row-major
    /// (row `j - 1` is level `j`, column `k` belongs to output sample `k`).
    pub details: Vec<Vec<f64>>,
    /// Hard-thresholded magnitudes, laid out as `details`.
    pub thresholded: Vec<Vec<f64>>,
    /// Per column, output samples the cascade held because its input was not finite.
    pub replaced: Vec<Vec<bool>>,
}

impl ChainOutput {
    fn ensure(&mut self, columns: usize, levels: usize, m: usize) {
        let grow = |v: &mut Vec<Vec<f64>>, n: usize| {
            v.resize_with(columns, Vec::new);
            for c in v.iter_mut() {
                if c.len() < n {
                    c.resize(n, 0.0);
                }
            }
        };
        grow(&mut self.acceleration, m);
        grow(&mut self.details, m * levels);
        grow(&mut self.thresholded, m * levels);
        self.replaced.resize_with(columns, Vec::new);
        for r in &mut self.replaced {
            if r.len() < m {
                r.resize(m, false);
            }
        }
    }
}

/// Counts -> acceleration -> decimate -> scale -> cascade, on chosen acceleration columns.
#[derive(Clone, Debug)]
pub struct Chain {
    converter: Converter,
    columns: Vec<usize>,
    decimators: Vec<Decimator>,
    cascades: Vec<Cascade>,
    levels: usize,
    input_scale: f64,
    /// Converted rows `[n, all columns]` for [`Chain::process`].
    accel: Vec<f64>,
    /// The chosen columns of it, one buffer each.
    picked: Vec<Vec<f64>>,
    /// One column of decimated acceleration times the input scale.
    scaled: Vec<f64>,
}

impl Chain {
    /// A chain for `calibration` on the acceleration columns `columns` (`None` = all of them,
    /// `3 * sets`: set 0 x, y, z, set 1 x, y, z, ...).
    ///
    /// # Errors
    /// [`EngineError::Ingest`] for an unusable calibration, [`EngineError::Config`] for a column
    /// out of range, no columns or a bad `input_scale`, [`EngineError::Decimate`] for rates the
    /// decimator cannot do (`fs_out` above the input rate, or not a ratio `down / up` with
    /// `up <= 1000`), [`EngineError::Wavelet`] for an unknown wavelet, levels out of range or
    /// bad thresholds.
    pub fn new(
        calibration: &Calibration,
        columns: Option<&[usize]>,
        config: &ChainConfig,
    ) -> Result<Self> {
        let converter =
            Converter::new(calibration).map_err(|e| EngineError::ingest("calibration", e))?;
        let all = converter.columns(Stage::Acceleration);
        let columns: Vec<usize> = match columns {
            None => (0..all).collect(),
            Some(c) => c.to_vec(),
        };
        if columns.is_empty() {
            return Err(EngineError::config(
                "calibration",
                "has no tri-axial set, so no acceleration to process",
            ));
        }
        if let Some(&c) = columns.iter().find(|&&c| c >= all) {
            return Err(EngineError::config(
                "column",
                format!("{c} out of range: the calibration gives {all} acceleration columns"),
            ));
        }
        let s = config.input_scale;
        if !(s.is_finite() && s > 0.0) {
            return Err(EngineError::config(
                "input_scale",
                format!("{s} must be finite and positive"),
            ));
        }
        let fs_in = f64::from(calibration.sample_rate_hz);
        let decimators = columns
            .iter()
            .map(|_| Decimator::new(fs_in, config.fs_out))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let cascades = columns
            .iter()
            .map(|_| Cascade::new(&config.wavelet, config.levels, config.thresholds.as_deref()))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Ok(Self {
            converter,
            picked: vec![Vec::new(); columns.len()],
            columns,
            decimators,
            cascades,
            levels: config.levels,
            input_scale: s,
            accel: Vec::new(),
            scaled: Vec::new(),
        })
    }

    /// Counts `[n, channels]` (row-major) to acceleration rows `[n, all columns]`, m/s^2 (NaN
    /// where a sample is invalid). `out` must hold `n * all columns` values.
    ///
    /// # Errors
    /// [`EngineError::Ingest`] if the lengths do not match the calibration's layout.
    pub fn convert(&mut self, counts: &[u16], out: &mut [f64]) -> Result<()> {
        self.converter
            .run(counts, Stage::Acceleration, out)
            .map_err(|e| EngineError::ingest("converting counts", e))
    }

    /// Decimate, scale and cascade the first `n` samples of each input (one per chain column,
    /// m/s^2 at the input rate, NaN where invalid: the decimator holds the last valid value).
    /// Returns the number of output samples, also in `out.len`.
    ///
    /// # Errors
    /// [`EngineError::Config`] if there are not as many inputs as columns or one is shorter
    /// than `n`; nothing is processed then.
    pub fn process_columns<T: AsRef<[f64]>>(
        &mut self,
        inputs: &[T],
        n: usize,
        out: &mut ChainOutput,
    ) -> Result<usize> {
        if inputs.len() != self.columns.len() {
            return Err(EngineError::config(
                "inputs",
                format!("{} for {} columns", inputs.len(), self.columns.len()),
            ));
        }
        if let Some(short) = inputs.iter().map(|x| x.as_ref().len()).find(|&l| l < n) {
            return Err(EngineError::config(
                "inputs",
                format!("{short} samples, fewer than the {n} asked for"),
            ));
        }
        let m = self.decimators.first().map_or(0, |d| d.output_len(n));
        let levels = self.levels;
        out.ensure(self.columns.len(), levels, m);
        let mut got = 0;
        for (c, (d, x)) in self.decimators.iter_mut().zip(inputs).enumerate() {
            got = d.process(&x.as_ref()[..n], &mut out.acceleration[c][..m])?;
        }
        out.len = got;
        if got == 0 {
            return Ok(0);
        }
        self.scaled.resize(got, 0.0);
        for (c, casc) in self.cascades.iter_mut().enumerate() {
            for (s, a) in self.scaled.iter_mut().zip(&out.acceleration[c][..got]) {
                *s = a * self.input_scale;
            }
            casc.process(
                &self.scaled,
                &mut out.details[c][..levels * got],
                &mut out.thresholded[c][..levels * got],
                &mut out.replaced[c][..got],
            )?;
        }
        Ok(got)
    }

    /// Counts `[n, channels]` through the whole chain; returns the number of output samples.
    ///
    /// # Errors
    /// Those of [`Chain::convert`].
    pub fn process(&mut self, counts: &[u16], out: &mut ChainOutput) -> Result<usize> {
        let nc = self.converter.n_channels();
        let all = self.converter.columns(Stage::Acceleration);
        if nc == 0 || counts.len() % nc != 0 {
            return Err(EngineError::config(
                "counts",
                format!(
                    "{} values are not whole samples of {nc} channels",
                    counts.len()
                ),
            ));
        }
        let n = counts.len() / nc;
        let mut accel = std::mem::take(&mut self.accel);
        accel.resize(n * all, 0.0);
        let converted = self.convert(counts, &mut accel);
        self.accel = accel;
        converted?;
        for (dst, &col) in self.picked.iter_mut().zip(&self.columns) {
            dst.clear();
            dst.extend(self.accel.chunks_exact(all).map(|row| row[col]));
        }
        let picked = std::mem::take(&mut self.picked);
        let r = self.process_columns(&picked, n, out);
        self.picked = picked;
        r
    }

    /// Back to the state of a new chain (decimator and cascade histories; the converter's
    /// counters are kept: see [`Chain::reset_counters`]).
    pub fn reset(&mut self) {
        for d in &mut self.decimators {
            d.reset();
        }
        for c in &mut self.cascades {
            c.reset();
        }
    }

    /// Zero the converter's counters.
    pub fn reset_counters(&mut self) {
        self.converter.reset_counters();
    }

    /// The converter (its layout and invalid-sample counters).
    pub fn converter(&self) -> &Converter {
        &self.converter
    }

    /// The acceleration columns the chain runs, in output order.
    pub fn columns(&self) -> &[usize] {
        &self.columns
    }

    /// The first column's decimator (all are alike).
    pub fn decimator(&self) -> &Decimator {
        &self.decimators[0]
    }

    /// Input rate, Hz (the calibration's).
    pub fn fs_in(&self) -> f64 {
        self.decimator().fs_in()
    }

    /// Decimated rate, Hz.
    pub fn fs_out(&self) -> f64 {
        self.decimator().fs_out()
    }

    /// Output samples the next `n` input samples will give.
    pub fn output_len(&self, n: usize) -> usize {
        self.decimator().output_len(n)
    }

    /// Decimator group delay, output samples.
    pub fn decimator_delay(&self) -> f64 {
        self.decimator().delay()
    }

    /// Cascade levels.
    pub fn levels(&self) -> usize {
        self.levels
    }

    /// Wavelet name.
    pub fn wavelet(&self) -> &str {
        self.cascades[0].wavelet().name()
    }

    /// Per level, the cascade's delay against pywt.swt, output samples.
    pub fn cascade_delays(&self) -> Vec<usize> {
        self.cascades[0].delays()
    }

    /// Per level threshold, in the cascade input's unit.
    pub fn thresholds(&self) -> &[f64] {
        self.cascades[0].thresholds()
    }

    /// Factor from m/s^2 to the cascade's input unit.
    pub fn input_scale(&self) -> f64 {
        self.input_scale
    }

    /// Input samples the first column's decimator held because they were not finite.
    pub fn replaced(&self) -> u64 {
        self.decimator().replaced()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cal() -> Calibration {
        Calibration::nominal(2, 0.037, 300.0)
    }

    /// Counts for 16 channels that convert to a broadband, finite acceleration.
    fn counts(n: usize) -> Vec<u16> {
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        (0..n * 16)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (15_000 + x % 25_000) as u16
            })
            .collect()
    }

    #[test]
    fn one_column_and_all_columns_agree_and_scale_only_the_cascade() {
        let cal = cal();
        let cfg = ChainConfig {
            fs_out: 1e4,
            ..ChainConfig::default()
        };
        let scaled = ChainConfig {
            input_scale: 0.1,
            ..cfg.clone()
        };
        let x = counts(20_000);
        let mut all = Chain::new(&cal, None, &cfg).unwrap();
        let mut one = Chain::new(&cal, Some(&[4]), &scaled).unwrap();
        let (mut oa, mut o1) = (ChainOutput::default(), ChainOutput::default());
        let m = all.process(&x, &mut oa).unwrap();
        assert_eq!(one.process(&x, &mut o1).unwrap(), m);
        assert!(m > 150);
        assert_eq!(oa.acceleration[4][..m], o1.acceleration[0][..m]);
        // The scaled chain's details are those of a cascade on acceleration * 0.1.
        let mut casc = Cascade::new("db3", 4, None).unwrap();
        let input: Vec<f64> = o1.acceleration[0][..m].iter().map(|a| a * 0.1).collect();
        let (mut d, mut t, mut r) = (vec![0.0; 4 * m], vec![0.0; 4 * m], vec![false; m]);
        casc.process(&input, &mut d, &mut t, &mut r).unwrap();
        assert_eq!(o1.details[0][..4 * m], d[..]);
        assert_ne!(oa.details[4][..4 * m], d[..]);
    }

    #[test]
    fn any_split_gives_the_same_output() {
        let cal = cal();
        let cfg = ChainConfig {
            fs_out: 1e4,
            ..ChainConfig::default()
        };
        let x = counts(12_000);
        let nc = 16;
        let mut whole = Chain::new(&cal, Some(&[2]), &cfg).unwrap();
        let mut o = ChainOutput::default();
        let m = whole.process(&x, &mut o).unwrap();
        let (acc, det) = (
            o.acceleration[0][..m].to_vec(),
            o.details[0][..4 * m].to_vec(),
        );
        let mut parts = Chain::new(&cal, Some(&[2]), &cfg).unwrap();
        let (mut a2, mut d2) = (Vec::new(), vec![Vec::new(); 4]);
        for chunk in x.chunks(nc * 777) {
            let k = parts.process(chunk, &mut o).unwrap();
            a2.extend_from_slice(&o.acceleration[0][..k]);
            for (j, d) in d2.iter_mut().enumerate() {
                d.extend_from_slice(&o.details[0][j * k..(j + 1) * k]);
            }
        }
        assert_eq!(a2, acc);
        for (j, d) in d2.iter().enumerate() {
            assert_eq!(d[..], det[j * m..(j + 1) * m]);
        }
    }

    #[test]
    fn refuses_what_it_cannot_run() {
        let cal = cal();
        let bad = |cfg: ChainConfig, cols: Option<&[usize]>| {
            Chain::new(&cal, cols, &cfg).unwrap_err().to_string()
        };
        let d = ChainConfig::default;
        let e = bad(d(), Some(&[6]));
        assert!(e.contains("column: 6 out of range"), "{e}");
        let e = bad(ChainConfig { fs_out: 2e6, ..d() }, None);
        assert!(e.starts_with("decimator:"), "{e}");
        let e = bad(
            ChainConfig {
                wavelet: "db99".into(),
                ..d()
            },
            None,
        );
        assert!(e.starts_with("wavelet cascade:"), "{e}");
        let e = bad(ChainConfig { levels: 0, ..d() }, None);
        assert!(e.starts_with("wavelet cascade:"), "{e}");
        let e = bad(
            ChainConfig {
                input_scale: f64::NAN,
                ..d()
            },
            None,
        );
        assert!(e.contains("input_scale"), "{e}");
        let mut c = Chain::new(&cal, None, &d()).unwrap();
        let e = c
            .process(&[0u16; 17], &mut ChainOutput::default())
            .unwrap_err();
        assert!(e.to_string().contains("whole samples"), "{e}");
    }
}
