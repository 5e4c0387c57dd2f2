//! What an engine or a recorder is started with.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;

use railfbg_ingest::Calibration;

use crate::chain::ChainConfig;
use crate::error::{EngineError, Result};

/// Where the interrogator's frames come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Source {
    /// UDP datagrams on this local address (port 0 picks a free port).
    Udp(SocketAddr),
    /// A capture file (.rfbg).
    Capture(PathBuf),
}

impl Source {
    /// `udp://host:port` or a capture path.
    pub fn parse(text: &str) -> Result<Self> {
        if let Some(rest) = text.strip_prefix("udp://") {
            let addr = rest
                .to_socket_addrs()
                .map_err(|e| EngineError::config("source", format!("{text:?}: {e}")))?
                .next()
                .ok_or_else(|| {
                    EngineError::config("source", format!("{text:?} names no address"))
                })?;
            return Ok(Source::Udp(addr));
        }
        if text.contains("://") {
            return Err(EngineError::config(
                "source",
                format!("{text:?}: expected udp://host:port or a capture file path"),
            ));
        }
        if text.is_empty() {
            return Err(EngineError::config("source", "empty"));
        }
        Ok(Source::Capture(PathBuf::from(text)))
    }
}

/// How fast a capture is replayed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pace {
    /// At the pace of the frames' timestamps (as the interrogator sent them).
    Recorded,
    /// As fast as the DSP goes, losing nothing: the reader waits for ring space and the DSP for
    /// queue space (back-pressure instead of drops).
    Max,
}

impl Pace {
    /// `"recorded"` or `"max"`.
    pub fn parse(text: &str) -> Result<Self> {
        match text {
            "recorded" => Ok(Pace::Recorded),
            "max" => Ok(Pace::Max),
            other => Err(EngineError::config(
                "pace",
                format!("{other:?}, expected \"recorded\" or \"max\""),
            )),
        }
    }
}

/// Everything [`Engine::start`](crate::Engine::start) needs.
#[derive(Clone, Debug)]
pub struct EngineConfig {
    /// Where frames come from.
    pub source: Source,
    /// Replay pace of a capture (ignored for UDP, which is always live).
    pub pace: Pace,
    /// The interrogator's calibration: the stream must carry its grating map and sample rate.
    pub calibration: Calibration,
    /// The DSP chain after the converter: decimated rate, wavelet, levels, thresholds and the
    /// input scale of the cascade (1 kHz, db3, 4 levels, the paper's, 1 by default).
    pub chain: ChainConfig,
    /// Output samples per feature block (100 = 0.1 s at 1 kHz).
    pub block_samples: usize,
    /// Feature blocks the queue to the consumer holds before blocks are dropped.
    pub queue_blocks: usize,
    /// Early datagrams the jitter buffer holds before it gives up on a missing one.
    pub jitter_datagrams: usize,
    /// Ring capacity between the threads, in samples (all channels of a sample count once).
    pub ring_samples: usize,
    /// Kernel receive buffer to ask for, bytes.
    pub recv_buffer_bytes: usize,
    /// Longest gap filled with invalid samples, in input samples; a longer one restarts the
    /// stream's time base (the block timestamps follow the next frame's).
    pub max_gap_samples: u64,
}

impl EngineConfig {
    /// The defaults for a source and a calibration.
    pub fn new(source: Source, calibration: Calibration) -> Self {
        let fs = f64::from(calibration.sample_rate_hz);
        Self {
            source,
            pace: Pace::Max,
            calibration,
            chain: ChainConfig::default(),
            block_samples: 100,
            queue_blocks: 64,
            jitter_datagrams: 16,
            // 1 s at 1 MS/s (32 MiB for 16 channels): rides out a DSP thread starved by a
            // loaded machine for most of a second.
            ring_samples: 1 << 20,
            recv_buffer_bytes: 32 << 20,
            max_gap_samples: (10.0 * fs) as u64,
        }
    }

    /// Check the values that do not need the stream (the DSP objects check the rest at start).
    pub fn validate(&self) -> Result<()> {
        let fs_out = self.chain.fs_out;
        if !(fs_out.is_finite() && fs_out > 0.0) {
            return Err(EngineError::config(
                "fs_out",
                format!("{fs_out} must be finite and positive"),
            ));
        }
        let positive = [
            ("block_samples", self.block_samples),
            ("queue_blocks", self.queue_blocks),
            ("jitter_datagrams", self.jitter_datagrams),
        ];
        for (field, v) in positive {
            if v == 0 {
                return Err(EngineError::config(field, "must be at least 1"));
            }
        }
        if self.block_samples > 1 << 20 {
            return Err(EngineError::config(
                "block_samples",
                format!("{} is above 1048576", self.block_samples),
            ));
        }
        if self.jitter_datagrams > 4096 {
            return Err(EngineError::config(
                "jitter_datagrams",
                format!("{} is above 4096", self.jitter_datagrams),
            ));
        }
        if self.ring_samples < crate::dsp::CHUNK {
            return Err(EngineError::config(
                "ring_samples",
                format!(
                    "{} is below the DSP chunk of {} samples",
                    self.ring_samples,
                    crate::dsp::CHUNK
                ),
            ));
        }
        Ok(())
    }
}

/// Everything [`Recorder::start`](crate::Recorder::start) needs.
#[derive(Clone, Debug)]
pub struct RecorderConfig {
    /// Local UDP address to listen on.
    pub addr: SocketAddr,
    /// Capture file to write (created or truncated).
    pub path: PathBuf,
    /// Early datagrams the jitter buffer holds.
    pub jitter_datagrams: usize,
    /// Datagrams queued for the writer thread before they are dropped (counted).
    pub queue_datagrams: usize,
    /// Kernel receive buffer to ask for, bytes.
    pub recv_buffer_bytes: usize,
}

impl RecorderConfig {
    /// Defaults: 16-datagram jitter buffer, 4096 queued datagrams (1 s at 1 MS/s in 256-sample
    /// frames), 32 MiB receive buffer.
    pub fn new(addr: SocketAddr, path: PathBuf) -> Self {
        Self {
            addr,
            path,
            jitter_datagrams: 16,
            queue_datagrams: 4096,
            recv_buffer_bytes: 32 << 20,
        }
    }
}
