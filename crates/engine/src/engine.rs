//! [`Engine`]: the two threads, the queue of blocks and the lifecycle.

use std::fs::File;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use railfbg_ingest::{CaptureReader, OnError};
use railfbg_ring::ring;

use crate::acquire::{run_capture, run_udp, Feed, LayoutCheck};
use crate::block::FeatureBlock;
use crate::chain::Chain;
use crate::config::{EngineConfig, Pace, Source};
use crate::counters::{set, Counters, Shared};
use crate::dsp::Dsp;
use crate::error::{EngineError, Result};
use crate::sequencer::Sequencer;
use crate::udp::{self, Receiver as UdpReceiver, MAX_DATAGRAM};

/// What [`Engine::next_block`] found.
#[derive(Debug)]
pub enum Next {
    /// The next feature block.
    Block(FeatureBlock),
    /// Nothing arrived within the timeout.
    Timeout,
    /// The stream has ended (end of the capture, or after [`Engine::stop`]) and every block
    /// has been handed out; the threads have been joined.
    End,
}

/// Figures fixed at start that a consumer needs to read the blocks.
#[derive(Clone, Debug, PartialEq)]
pub struct EngineInfo {
    /// Input sample rate, Hz (the calibration's).
    pub fs_in: f64,
    /// Decimated rate, Hz.
    pub fs_out: f64,
    /// Acceleration columns (`3 * sets`).
    pub columns: usize,
    /// Photodiode channels per sample.
    pub n_channels: usize,
    /// Cascade levels.
    pub levels: usize,
    /// Output samples per block.
    pub block_samples: usize,
    /// Decimator group delay, output samples (see [`FeatureBlock::t0_ns`]).
    pub decimator_delay: f64,
    /// Per level, the cascade's delay against pywt.swt, output samples.
    pub cascade_delays: Vec<usize>,
    /// Per level threshold, in the cascade input's unit (m/s^2 times `input_scale`).
    pub thresholds: Vec<f64>,
    /// Factor from m/s^2 to the cascade's input unit (see [`ChainConfig::input_scale`](crate::ChainConfig::input_scale)).
    pub input_scale: f64,
    /// The bound UDP address (None for a capture).
    pub local_addr: Option<SocketAddr>,
}

/// Counters and the stop flag of an engine or recorder, shareable between threads.
#[derive(Clone, Debug)]
pub struct EngineHandle {
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
}

impl EngineHandle {
    /// A snapshot of the counters.
    pub fn counters(&self) -> Counters {
        self.shared.snapshot()
    }

    /// Ask the threads to stop (the owner's `stop` joins them).
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Release);
    }
}

/// The real-time chain: an acquisition thread and a DSP thread joined by the sample ring, and a
/// bounded queue of feature blocks to the consumer (see the crate docs).
pub struct Engine {
    info: EngineInfo,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
    threads: Vec<(&'static str, JoinHandle<()>)>,
    blocks: Receiver<FeatureBlock>,
    recycle: Sender<FeatureBlock>,
    ended: bool,
    error_reported: bool,
}

fn spawn(
    name: &'static str,
    f: impl FnOnce() + Send + 'static,
) -> Result<(&'static str, JoinHandle<()>)> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map(|h| (name, h))
        .map_err(|e| EngineError::Thread {
            name,
            reason: format!("could not start: {e}"),
        })
}

pub(crate) fn handle(shared: Arc<Shared>, stop: Arc<AtomicBool>) -> EngineHandle {
    EngineHandle { shared, stop }
}

/// Join threads; the first that panicked is the error.
pub(crate) fn join_all(threads: &mut Vec<(&'static str, JoinHandle<()>)>) -> Result<()> {
    let mut first = Ok(());
    for (name, h) in threads.drain(..) {
        if h.join().is_err() && first.is_ok() {
            first = Err(EngineError::Thread {
                name,
                reason: "panicked".into(),
            });
        }
    }
    first
}

/// Open a capture and check its first good frame against the calibration's layout.
fn open_capture(path: &std::path::Path, check: &mut LayoutCheck) -> Result<CaptureReader<File>> {
    let shown = path.display().to_string();
    let open = || {
        File::open(path).map_err(|e| EngineError::Io {
            context: format!("opening capture {shown}"),
            source: e,
        })
    };
    let mut probe = CaptureReader::new(open()?, OnError::Resync)
        .map_err(|e| EngineError::ingest(format!("capture {shown}"), e))?;
    let first = probe
        .next_frame()
        .map_err(|e| EngineError::ingest(format!("capture {shown}"), e))?
        .map(|f| f.info.sequence);
    match (first, probe.layout()) {
        (Some(seq), Some(layout)) => check.check(layout, seq).map_err(|reason| {
            EngineError::config("calibration", format!("capture {shown}: {reason}"))
        })?,
        _ => {
            return Err(EngineError::config(
                "source",
                format!("capture {shown} holds no good frame"),
            ))
        }
    }
    CaptureReader::new(open()?, OnError::Resync)
        .map_err(|e| EngineError::ingest(format!("capture {shown}"), e))
}

impl Engine {
    /// Check the config, build the DSP objects, open the source and start the threads. Every
    /// problem that can be seen before the first frame is an error here: a bad value, a bad
    /// calibration, a port that cannot be bound, a capture that cannot be read or does not
    /// match the calibration.
    pub fn start(config: EngineConfig) -> Result<Self> {
        config.validate()?;
        let cal = &config.calibration;
        let chain = Chain::new(cal, None, &config.chain)?;
        let layout = cal
            .layout()
            .map_err(|e| EngineError::ingest("calibration", e))?;
        let nc = chain.converter().n_channels();
        let cols = chain.columns().len();
        let mut check = LayoutCheck::calibration(layout);
        let (producer, consumer) = ring::<u16>(config.ring_samples.saturating_mul(nc))?;
        let shared = Arc::new(Shared::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (marker_tx, marker_rx) = mpsc::channel();
        let (block_tx, block_rx) = mpsc::sync_channel(config.queue_blocks);
        let (recycle_tx, recycle_rx) = mpsc::channel();
        let backpressure = matches!(config.source, Source::Capture(_)) && config.pace == Pace::Max;
        let seq = Sequencer::new(config.jitter_datagrams, MAX_DATAGRAM);
        let mut feed = Feed::new(
            producer,
            marker_tx,
            nc,
            config.max_gap_samples,
            backpressure,
            stop.clone(),
            shared.clone(),
        );
        let info = EngineInfo {
            fs_in: chain.fs_in(),
            fs_out: chain.fs_out(),
            columns: cols,
            n_channels: nc,
            levels: chain.levels(),
            block_samples: config.block_samples,
            decimator_delay: chain.decimator_delay(),
            cascade_delays: chain.cascade_delays(),
            thresholds: chain.thresholds().to_vec(),
            input_scale: chain.input_scale(),
            local_addr: None,
        };
        let dsp = Dsp::new(
            consumer,
            marker_rx,
            block_tx,
            recycle_rx,
            chain,
            config.block_samples,
            backpressure,
            stop.clone(),
            shared.clone(),
        )?;
        let mut info = info;
        let acquire: Box<dyn FnOnce() + Send> = match &config.source {
            Source::Udp(addr) => {
                let (socket, granted) = udp::bind(*addr, config.recv_buffer_bytes)?;
                set(&shared.socket_buffer_bytes, granted as u64);
                let rx = UdpReceiver::new(socket);
                info.local_addr = rx.local_addr().ok();
                let (sh, st) = (shared.clone(), stop.clone());
                Box::new(move || run_udp(rx, seq, check, &mut feed, &sh, &st))
            }
            Source::Capture(path) => {
                let reader = open_capture(path, &mut check)?;
                let (sh, st, pace) = (shared.clone(), stop.clone(), config.pace);
                Box::new(move || run_capture(reader, pace, seq, check, &mut feed, &sh, &st))
            }
        };
        let mut threads = vec![spawn("railfbg-dsp", move || dsp.run())?];
        match spawn("railfbg-acquire", acquire) {
            Ok(t) => threads.push(t),
            Err(e) => {
                // The DSP thread ends once the marker sender (inside the closure) is gone.
                stop.store(true, Ordering::Release);
                let _ = join_all(&mut threads);
                return Err(e);
            }
        }
        Ok(Self {
            info,
            shared,
            stop,
            threads,
            blocks: block_rx,
            recycle: recycle_tx,
            ended: false,
            error_reported: false,
        })
    }

    /// Figures fixed at start.
    pub fn info(&self) -> &EngineInfo {
        &self.info
    }

    /// A snapshot of the counters.
    pub fn counters(&self) -> Counters {
        self.shared.snapshot()
    }

    /// A handle that reads the counters and asks for a stop from any thread, without the
    /// engine itself (which a consumer may be blocked in).
    pub fn handle(&self) -> EngineHandle {
        EngineHandle {
            shared: self.shared.clone(),
            stop: self.stop.clone(),
        }
    }

    /// The next block, waiting up to `timeout`. After the last block of a stream that has ended
    /// the threads are joined and [`Next::End`] is returned (then and on every later call);
    /// if a thread failed, that failure is returned once as an error instead of the first End.
    pub fn next_block(&mut self, timeout: Duration) -> Result<Next> {
        if !self.ended {
            match self.blocks.recv_timeout(timeout) {
                Ok(b) => return Ok(Next::Block(b)),
                Err(RecvTimeoutError::Timeout) => return Ok(Next::Timeout),
                Err(RecvTimeoutError::Disconnected) => {
                    self.ended = true;
                    self.stop.store(true, Ordering::Release);
                    join_all(&mut self.threads)?;
                }
            }
        }
        if let Some(e) = self.failure() {
            return Err(e);
        }
        Ok(Next::End)
    }

    fn failure(&mut self) -> Option<EngineError> {
        let c = self.shared.snapshot();
        if c.thread_error.is_empty() || self.error_reported {
            return None;
        }
        self.error_reported = true;
        Some(EngineError::Thread {
            name: "engine",
            reason: c.thread_error,
        })
    }

    /// Give a block's buffers back for reuse (optional: dropping it is fine too).
    pub fn recycle(&self, block: FeatureBlock) {
        let _ = self.recycle.send(block);
    }

    /// Stop reading, let the DSP thread drain the ring and deliver the last partial block, and
    /// join both threads. Blocks already queued stay available to [`next_block`](Self::next_block).
    pub fn stop(&mut self) -> Result<()> {
        self.stop.store(true, Ordering::Release);
        join_all(&mut self.threads)
    }

    /// Whether the threads are still running.
    pub fn running(&self) -> bool {
        self.threads.iter().any(|(_, h)| !h.is_finished())
    }
}

impl Drop for Engine {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        let _ = join_all(&mut self.threads);
    }
}

/// How long [`Engine::next_block`] callers usually wait per call.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_millis(500);
