//! The real-time chain of railfbg on threads.
//!
//! ```text
//!  UDP socket (recvmmsg) ─┐                                   ┌─> FeatureBlock queue -> consumer
//!  capture file ──────────┴─> acquisition thread ─> ring ─> DSP thread: one Chain
//!                           decode, layout check,   u16      Converter -> Decimator per column
//!                           jitter buffer, gaps     counts   -> x input_scale -> Cascade per column
//! ```
//!
//! - The acquisition thread reads datagrams in batches from a socket
//!   with a large receive buffer, or a capture at its recorded pace or as fast as the DSP goes.
//!   It decodes each frame (bad ones are counted by [`MalformedCause`], never fatal), checks its
//!   layout against the calibration, puts datagrams back in order ([`Sequencer`], a small jitter
//!   buffer), and pushes the counts into the railfbg-ring. It never blocks on the DSP for a live
//!   source: a full ring is an overrun, counted and filled like a gap.
//! - A sequence gap becomes that many invalid samples (NaN acceleration) at its place in the
//!   stream, so time stays aligned: the decimator holds them at the last valid value (the
//!   railfbg-decimate rule) and the output samples whose filter support they touch are flagged
//!   invalid in [`FeatureBlock::valid`]. Gaps longer than `max_gap_samples` restart the time base.
//! - The DSP thread converts counts to acceleration, decimates every column (1 MS/s -> 1 kHz by
//!   default) and runs the wavelet cascade on each (scaled by the chain's input scale) with a
//!   [`Chain`] (the thread-free composition `railfbg._core.Chain` runs from Python too), and
//!   fills [`FeatureBlock`]s of a fixed number of output samples, stamped from the first
//!   frame's timestamp and the decimator's delay.
//!   Blocks go to the consumer through a bounded queue; a full queue drops the block (counted) for
//!   a live source, and waits for a capture replayed at [`Pace::Max`].
//! - [`Counters`] snapshot every count; per-thread CPU time comes from `CLOCK_THREAD_CPUTIME_ID`.
//! - [`Recorder`] is the acquisition side alone, writing a capture from a live stream.
//!
//! Nothing allocates per sample: the ring, the jitter buffer slots, the DSP scratch and the block
//! buffers (recycled through [`Engine::recycle`]) are allocated at start.
#![deny(missing_docs)]
#![deny(unsafe_op_in_unsafe_fn)]

mod acquire;
mod block;
mod chain;
mod config;
mod counters;
pub mod cpu;
mod dsp;
mod engine;
mod error;
mod record;
pub mod sequencer;
pub mod udp;

pub use block::FeatureBlock;
pub use chain::{Chain, ChainConfig, ChainOutput};
pub use config::{EngineConfig, Pace, RecorderConfig, Source};
pub use counters::{Counters, MalformedCause};
pub use dsp::CHUNK;
pub use engine::{Engine, EngineHandle, EngineInfo, Next, DEFAULT_TIMEOUT};
pub use error::{EngineError, Result};
pub use record::Recorder;
pub use sequencer::Sequencer;
