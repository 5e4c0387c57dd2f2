//! The DSP thread: ring -> [`Chain`] (Converter -> one Decimator per acceleration column ->
//! input scale -> one WaveletCascade per column) -> feature blocks. The thread adds what a
//! stream needs around the chain: gap fill, validity per output sample, block assembly.
//!
//! Markers from the acquisition thread say where, in the ring's sample sequence, the stream
//! starts (with its first timestamp), where gaps are (so many invalid samples go in there,
//! keeping time aligned) and where it ends. A marker is sent before the samples after it are
//! committed to the ring, and the DSP thread looks at the ring before the markers, so it never
//! reads past a marker it has not seen.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use railfbg_decimate::{finite::all_finite, Decimator};
use railfbg_ring::Consumer;

use crate::block::FeatureBlock;
use crate::chain::{Chain, ChainOutput};
use crate::counters::{add, set, Shared};
use crate::cpu::thread_cpu_ns;
use crate::error::{EngineError, Result};

/// Samples the DSP thread takes from the ring at most per pass.
pub const CHUNK: usize = 4096;

/// What the acquisition thread tells the DSP thread, at a position in the ring's samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Marker {
    /// The stream (re)starts here; its first sample was taken at `t0_ns`.
    Start { at: u64, t0_ns: u64 },
    /// `samples` samples are missing here.
    Gap { at: u64, samples: u64 },
    /// Nothing follows.
    End { at: u64 },
}

impl Marker {
    fn at(&self) -> u64 {
        match *self {
            Marker::Start { at, .. } | Marker::Gap { at, .. } | Marker::End { at } => at,
        }
    }
}

/// Input-sample span of one output sample of a decimator: composes each stage's
/// `out[k] = sum_i h[i] u[k*down - i]` (u: the input upsampled by `up`) back to the input.
#[derive(Clone, Debug)]
pub(crate) struct Support {
    /// (up, down, taps), last stage first.
    stages: Vec<(i128, i128, i128)>,
}

impl Support {
    pub fn of(d: &Decimator) -> Self {
        Self {
            stages: d
                .stages()
                .iter()
                .rev()
                .map(|s| (s.up() as i128, s.down() as i128, s.taps().len() as i128))
                .collect(),
        }
    }

    /// First and last input sample (inclusive) output sample `m` combines.
    pub fn span(&self, m: u64) -> (u64, u64) {
        let (mut lo, mut hi) = (i128::from(m), i128::from(m));
        for &(up, down, taps) in &self.stages {
            lo = (lo * down - (taps - 1)).div_euclid(up)
                + i128::from((lo * down - (taps - 1)).rem_euclid(up) != 0);
            hi = (hi * down).div_euclid(up);
        }
        (lo.max(0) as u64, hi.max(0) as u64)
    }
}

/// Everything the DSP thread owns.
pub(crate) struct Dsp {
    pub consumer: Consumer<u16>,
    pub markers: Receiver<Marker>,
    pub blocks: SyncSender<FeatureBlock>,
    pub recycled: Receiver<FeatureBlock>,
    pub chain: Chain,
    pub block_samples: usize,
    pub backpressure: bool,
    pub stop: Arc<AtomicBool>,
    pub shared: Arc<Shared>,
    state: State,
}

/// Buffers and positions.
struct State {
    nc: usize,
    cols: usize,
    levels: usize,
    support: Support,
    delay: f64,
    pending: VecDeque<Marker>,
    disconnected: bool,
    /// Ring samples consumed.
    consumed: u64,
    /// Input and output samples since the stream (re)started.
    in_index: u64,
    out_index: u64,
    t0_ns: u64,
    started: bool,
    block_index: u64,
    accel: Vec<f64>,
    colbuf: Vec<Vec<f64>>,
    /// The chain's outputs of the last pass.
    out: ChainOutput,
    valid: Vec<Vec<bool>>,
    /// Per column, invalid input spans `[start, end)` still within reach of a future output.
    invalid: Vec<VecDeque<(u64, u64)>>,
    block: Option<FeatureBlock>,
    spare: Vec<FeatureBlock>,
}

impl Dsp {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        consumer: Consumer<u16>,
        markers: Receiver<Marker>,
        blocks: SyncSender<FeatureBlock>,
        recycled: Receiver<FeatureBlock>,
        chain: Chain,
        block_samples: usize,
        backpressure: bool,
        stop: Arc<AtomicBool>,
        shared: Arc<Shared>,
    ) -> Result<Self> {
        let nc = chain.converter().n_channels();
        let cols = chain.columns().len();
        if cols
            != chain
                .converter()
                .columns(railfbg_ingest::Stage::Acceleration)
        {
            return Err(EngineError::config(
                "chain",
                "the DSP thread runs every acceleration column",
            ));
        }
        let levels = chain.levels();
        let support = Support::of(chain.decimator());
        let delay = chain.decimator_delay();
        // An output needs at least one new input sample, so a chunk never gives more outputs
        // than inputs (the rate only goes down).
        let max_out = CHUNK + 1;
        let state = State {
            nc,
            cols,
            levels,
            support,
            delay,
            pending: VecDeque::new(),
            disconnected: false,
            consumed: 0,
            in_index: 0,
            out_index: 0,
            t0_ns: 0,
            started: false,
            block_index: 0,
            accel: vec![0.0; CHUNK * cols],
            colbuf: vec![vec![0.0; CHUNK]; cols],
            out: ChainOutput {
                len: 0,
                acceleration: vec![vec![0.0; max_out]; cols],
                details: vec![vec![0.0; max_out * levels]; cols],
                thresholded: vec![vec![0.0; max_out * levels]; cols],
                replaced: vec![vec![false; max_out]; cols],
            },
            valid: vec![vec![true; max_out]; cols],
            invalid: vec![VecDeque::new(); cols],
            block: None,
            spare: Vec::new(),
        };
        Ok(Self {
            consumer,
            markers,
            blocks,
            recycled,
            chain,
            block_samples,
            backpressure,
            stop,
            shared,
            state,
        })
    }

    /// Run until the end marker (or the acquisition thread is gone and the ring is empty).
    pub fn run(mut self) {
        if let Err(e) = self.run_inner() {
            self.shared.thread_failed(&format!("dsp: {e}"));
            // Nothing downstream works any more: stop reading too.
            self.stop.store(true, Ordering::Release);
        }
        set(&self.shared.cpu_dsp_ns, thread_cpu_ns());
    }

    fn run_inner(&mut self) -> Result<()> {
        // A pass has a fixed cost (thread wake-up, a cascade call per column, the counters):
        // at 1 MS/s, waiting up to 4 ms lets a whole chunk gather instead of ~1 ms of samples.
        let mut waits = 0;
        let nap = if self.backpressure {
            Duration::from_micros(100)
        } else {
            Duration::from_millis(1)
        };
        loop {
            // Ring first, then markers: a marker is sent before the samples that follow it.
            let avail = (self.consumer.slots() / self.state.nc) as u64;
            loop {
                match self.markers.try_recv() {
                    Ok(m) => self.state.pending.push_back(m),
                    Err(TryRecvError::Empty) => break,
                    Err(TryRecvError::Disconnected) => {
                        self.state.disconnected = true;
                        break;
                    }
                }
            }
            if let Some(&m) = self.state.pending.front() {
                if m.at() <= self.state.consumed {
                    self.state.pending.pop_front();
                    match m {
                        Marker::Start { t0_ns, .. } => self.start(t0_ns)?,
                        Marker::Gap { samples, .. } => self.gap(samples)?,
                        Marker::End { .. } => {
                            self.flush_block();
                            return Ok(());
                        }
                    }
                    continue;
                }
            }
            let limit = self
                .state
                .pending
                .front()
                .map_or(u64::MAX, |m| m.at() - self.state.consumed);
            let n = avail.min(limit).min(CHUNK as u64) as usize;
            if n == 0 {
                if self.state.disconnected && self.state.pending.is_empty() {
                    self.flush_block();
                    return Ok(());
                }
                std::thread::sleep(nap);
                continue;
            }
            // Let a whole chunk gather unless a marker is waiting: fewer, larger passes.
            if n < CHUNK && self.state.pending.is_empty() && waits < 4 {
                waits += 1;
                std::thread::sleep(nap);
                continue;
            }
            waits = 0;
            self.counts(n)?;
            set(&self.shared.cpu_dsp_ns, thread_cpu_ns());
        }
    }

    fn start(&mut self, t0_ns: u64) -> Result<()> {
        if self.state.started {
            self.flush_block();
            self.chain.reset();
            for iv in &mut self.state.invalid {
                iv.clear();
            }
            self.state.in_index = 0;
            self.state.out_index = 0;
        }
        self.state.started = true;
        self.state.t0_ns = t0_ns;
        Ok(())
    }

    /// `samples` invalid samples on every column.
    fn gap(&mut self, samples: u64) -> Result<()> {
        let mut left = samples;
        while left > 0 {
            let k = left.min(CHUNK as u64) as usize;
            let at = self.state.in_index;
            for (col, iv) in self.state.colbuf.iter_mut().zip(&mut self.state.invalid) {
                col[..k].fill(f64::NAN);
                push_span(iv, at, at + k as u64);
            }
            self.columns(k)?;
            left -= k as u64;
        }
        Ok(())
    }

    /// `n` samples of counts from the ring.
    fn counts(&mut self, n: usize) -> Result<()> {
        let (nc, cols) = (self.state.nc, self.state.cols);
        {
            let chunk = self.consumer.read_chunk(n * nc)?;
            let (a, b) = chunk.as_slices();
            // Pushes are whole samples and the capacity is a whole number of samples, so the
            // wrap point falls between samples.
            let split = a.len() / nc * cols;
            let accel = &mut self.state.accel[..n * cols];
            let (acc_a, acc_b) = accel.split_at_mut(split);
            let chain = &mut self.chain;
            chain.convert(a, acc_a)?;
            chain.convert(b, acc_b)?;
            chunk.commit_all();
        }
        self.state.consumed += n as u64;
        self.publish_invalid();
        let at = self.state.in_index;
        let State {
            accel,
            colbuf,
            invalid,
            ..
        } = &mut self.state;
        for (c, (col, iv)) in colbuf.iter_mut().zip(invalid.iter_mut()).enumerate() {
            for (dst, row) in col[..n].iter_mut().zip(accel.chunks_exact(cols)) {
                *dst = row[c];
            }
            if !all_finite(&col[..n]) {
                let mut k = 0;
                while k < n {
                    if col[k].is_finite() {
                        k += 1;
                        continue;
                    }
                    let s = k;
                    while k < n && !col[k].is_finite() {
                        k += 1;
                    }
                    push_span(iv, at + s as u64, at + k as u64);
                }
            }
        }
        self.columns(n)
    }

    fn publish_invalid(&self) {
        let (mut dark, mut sat, mut range) = (0, 0, 0);
        let converter = self.chain.converter();
        for c in converter.invalid_counts() {
            dark += c.dark;
            sat += c.saturated;
            range += c.out_of_range;
        }
        set(&self.shared.invalid_dark, dark);
        set(&self.shared.invalid_saturated, sat);
        set(&self.shared.invalid_out_of_range, range);
        set(
            &self.shared.invalid_samples,
            converter.invalid_samples().iter().sum(),
        );
    }

    /// Run the first `n` samples of every column buffer through the chain, then fill blocks.
    fn columns(&mut self, n: usize) -> Result<()> {
        let st = &mut self.state;
        let m = self.chain.process_columns(&st.colbuf, n, &mut st.out)?;
        st.in_index += n as u64;
        if m == 0 {
            return Ok(());
        }
        let any_invalid = st.invalid.iter().any(|iv| !iv.is_empty());
        for k in 0..m {
            let (lo, hi) = if any_invalid {
                st.support.span(st.out_index + k as u64)
            } else {
                (0, 0)
            };
            for (valid, iv) in st.valid.iter_mut().zip(st.invalid.iter_mut()) {
                valid[k] = !any_invalid || !hits(iv, lo, hi);
            }
        }
        self.assemble(m);
        self.state.out_index += m as u64;
        Ok(())
    }

    fn take_block(&mut self, first: u64) -> FeatureBlock {
        let st = &mut self.state;
        let mut b = match self.recycled.try_recv() {
            Ok(b) if b.capacity() == self.block_samples => b,
            _ => st
                .spare
                .pop()
                .unwrap_or_else(|| FeatureBlock::new(self.block_samples, st.cols, st.levels)),
        };
        let t = (first as f64 - st.delay) * 1e9 / self.chain.fs_out();
        b.reset(st.block_index, st.t0_ns as i64 + t.round() as i64, first);
        st.block_index += 1;
        b
    }

    fn assemble(&mut self, m: usize) {
        let mut k0 = 0;
        while k0 < m {
            let mut b = match self.state.block.take() {
                Some(b) => b,
                None => self.take_block(self.state.out_index + k0 as u64),
            };
            let st = &self.state;
            let (cols, levels, cap) = (st.cols, st.levels, b.capacity());
            let s = b.room().min(m - k0);
            let at = b.len;
            for k in 0..s {
                for c in 0..cols {
                    b.acceleration[(at + k) * cols + c] = st.out.acceleration[c][k0 + k];
                    b.valid[(at + k) * cols + c] = st.valid[c][k0 + k];
                }
            }
            for c in 0..cols {
                for j in 0..levels {
                    let dst = (c * levels + j) * cap + at;
                    let src = j * m + k0;
                    b.details[dst..dst + s].copy_from_slice(&st.out.details[c][src..src + s]);
                    b.thresholded[dst..dst + s]
                        .copy_from_slice(&st.out.thresholded[c][src..src + s]);
                }
            }
            b.len += s;
            k0 += s;
            if b.room() == 0 {
                self.deliver(b);
            } else {
                self.state.block = Some(b);
            }
        }
    }

    fn flush_block(&mut self) {
        if let Some(b) = self.state.block.take() {
            if b.len > 0 {
                self.deliver(b);
            } else {
                self.state.spare.push(b);
            }
        }
    }

    fn deliver(&mut self, mut b: FeatureBlock) {
        b.finish();
        let mut b = b;
        loop {
            match self.blocks.try_send(b) {
                Ok(()) => {
                    add(&self.shared.blocks, 1);
                    return;
                }
                Err(TrySendError::Full(back)) => {
                    if self.backpressure && !self.stop.load(Ordering::Acquire) {
                        b = back;
                        std::thread::sleep(Duration::from_micros(200));
                        continue;
                    }
                    add(&self.shared.queue_drops, 1);
                    self.state.spare.push(back);
                    return;
                }
                Err(TrySendError::Disconnected(back)) => {
                    add(&self.shared.queue_drops, 1);
                    self.state.spare.push(back);
                    return;
                }
            }
        }
    }
}

/// Add `[s, e)` to sorted spans, merging with the last when they touch.
fn push_span(iv: &mut VecDeque<(u64, u64)>, s: u64, e: u64) {
    if let Some(last) = iv.back_mut() {
        if last.1 >= s {
            last.1 = last.1.max(e);
            return;
        }
    }
    iv.push_back((s, e));
}

/// Whether any span meets `[lo, hi]`; spans wholly before `lo` are dropped (`lo` only grows).
fn hits(iv: &mut VecDeque<(u64, u64)>, lo: u64, hi: u64) -> bool {
    while iv.front().is_some_and(|f| f.1 <= lo) {
        iv.pop_front();
    }
    iv.front().is_some_and(|f| f.0 <= hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn support_of_a_single_integer_stage() {
        let d = Decimator::with_stages(1e3, vec![(1, 10, vec![0.1; 25])]).unwrap();
        let s = Support::of(&d);
        assert_eq!(s.span(0), (0, 0));
        assert_eq!(s.span(5), (26, 50));
    }

    #[test]
    fn support_of_two_stages_matches_an_impulse_probe() {
        // Probe: an impulse at input i changes output m exactly when i is in m's span (positive
        // taps, so nothing cancels).
        let stages = vec![(1, 4, vec![1.0; 9]), (1, 5, vec![1.0; 11])];
        let s = Support::of(&Decimator::with_stages(1e4, stages.clone()).unwrap());
        for i in [0usize, 3, 17, 40, 133] {
            let mut x = vec![0.0; 400];
            x[i] = 1.0;
            let mut d = Decimator::with_stages(1e4, stages.clone()).unwrap();
            let mut y = vec![0.0; 40];
            let m = d.process(&x, &mut y).unwrap();
            for (k, v) in y[..m].iter().enumerate() {
                let (lo, hi) = s.span(k as u64);
                let inside = (lo..=hi).contains(&(i as u64));
                assert_eq!(
                    *v != 0.0,
                    inside,
                    "impulse {i}, output {k}, span {lo}..={hi}"
                );
            }
        }
    }

    #[test]
    fn spans_merge_and_expire() {
        let mut iv = VecDeque::new();
        push_span(&mut iv, 10, 20);
        push_span(&mut iv, 20, 25);
        push_span(&mut iv, 40, 41);
        assert_eq!(iv, [(10, 25), (40, 41)]);
        assert!(!hits(&mut iv, 0, 9));
        assert!(hits(&mut iv, 5, 10));
        assert!(!hits(&mut iv, 25, 39));
        assert_eq!(iv.len(), 1);
        assert!(hits(&mut iv, 30, 40));
    }
}
