//! The engine end to end in Rust: capture replay against the stages run by hand, loss and
//! reorder over real UDP on loopback, the recorder's round trip, and start-up errors.
#![cfg(test)]

use std::net::UdpSocket;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use railfbg_decimate::Decimator;
use railfbg_engine::{
    Engine, EngineConfig, EngineError, FeatureBlock, MalformedCause, Next, Recorder,
    RecorderConfig, Source,
};
use railfbg_ingest::{frame, read_all, Calibration, CaptureWriter, Converter, OnError, Stage};
use railfbg_wavelet::Cascade;

const SPF: usize = 256;
const T0: u64 = 1_700_000_000_000_000_000;

fn cal() -> Calibration {
    Calibration::nominal(2, 0.037, 300.0)
}

fn counts(n: usize, seed: u64) -> Vec<u16> {
    let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..n * 16)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (15_000 + x % 25_000) as u16
        })
        .collect()
}

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("railfbg-engine-{}-{name}", std::process::id()))
}

/// Converter -> Decimator -> `x * scale` -> Cascade over everything at once: (acceleration
/// [m x 6], details per column [levels x m]).
fn by_hand(c: &[u16], scale: f64) -> (Vec<f64>, Vec<Vec<f64>>) {
    let cal = cal();
    let mut conv = Converter::new(&cal).unwrap();
    let n = c.len() / 16;
    let mut acc = vec![0.0; n * 6];
    conv.run(c, Stage::Acceleration, &mut acc).unwrap();
    let mut dec_cols = Vec::new();
    let mut details = Vec::new();
    for col in 0..6 {
        let x: Vec<f64> = acc.chunks_exact(6).map(|r| r[col]).collect();
        let mut d = Decimator::new(1e6, 1e3).unwrap();
        let mut y = vec![0.0; d.output_len(n)];
        let m = d.process(&x, &mut y).unwrap();
        y.truncate(m);
        let mut casc = Cascade::new("db3", 4, None).unwrap();
        let (mut det, mut thr, mut rep) = (vec![0.0; 4 * m], vec![0.0; 4 * m], vec![false; m]);
        let scaled: Vec<f64> = y.iter().map(|v| v * scale).collect();
        casc.process(&scaled, &mut det, &mut thr, &mut rep).unwrap();
        dec_cols.push(y);
        details.push(det);
    }
    let m = dec_cols[0].len();
    let acc_out = (0..m)
        .flat_map(|k| (0..6).map(move |c| (k, c)))
        .map(|(k, c)| dec_cols[c][k])
        .collect();
    (acc_out, details)
}

fn drain(e: &mut Engine) -> Vec<FeatureBlock> {
    let mut out = Vec::new();
    loop {
        match e.next_block(Duration::from_secs(5)).unwrap() {
            Next::Block(b) => out.push(b),
            Next::End => return out,
            Next::Timeout => panic!("no block within 5 s"),
        }
    }
}

fn joined(blocks: &[FeatureBlock]) -> (Vec<f64>, Vec<Vec<f64>>) {
    let acc = blocks
        .iter()
        .flat_map(|b| b.acceleration.iter().copied())
        .collect();
    let details = (0..6)
        .map(|c| {
            (1..=4)
                .flat_map(|j| {
                    blocks
                        .iter()
                        .flat_map(move |b| b.details_of(c, j).iter().copied())
                })
                .collect()
        })
        .collect();
    (acc, details)
}

fn datagrams(c: &[u16]) -> Vec<Vec<u8>> {
    let layout = cal().layout().unwrap();
    c.chunks(SPF * 16)
        .enumerate()
        .map(|(k, chunk)| {
            let mut out = Vec::new();
            let t = T0 + (k * SPF * 1000) as u64;
            frame::encode(&layout, k as u64, t, chunk, &mut out).unwrap();
            out
        })
        .collect()
}

fn send(port: u16, dgrams: &[&[u8]]) {
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    for (i, d) in dgrams.iter().enumerate() {
        s.send_to(d, ("127.0.0.1", port)).unwrap();
        if i % 16 == 15 {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

fn wait(mut cond: impl FnMut() -> bool) {
    let end = Instant::now() + Duration::from_secs(10);
    while !cond() {
        assert!(Instant::now() < end, "timed out");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn capture_replay_matches_the_stages_run_by_hand() {
    let c = counts(230_000, 1);
    let path = temp("replay.rfbg");
    let mut w = CaptureWriter::new(
        std::fs::File::create(&path).unwrap(),
        cal().layout().unwrap(),
        0,
    )
    .unwrap();
    w.write_counts(&c, SPF, T0).unwrap();
    w.finish().unwrap();
    let mut cfg = EngineConfig::new(Source::Capture(path.clone()), cal());
    cfg.block_samples = 64;
    let mut e = Engine::start(cfg).unwrap();
    let blocks = drain(&mut e);
    assert!(!e.running());
    let (acc, det) = joined(&blocks);
    let (ref_acc, ref_det) = by_hand(&c, 1.0);
    assert_eq!(acc, ref_acc);
    assert_eq!(det, ref_det);
    assert_eq!(
        blocks.iter().map(|b| b.len).collect::<Vec<_>>(),
        [64, 64, 64, 38]
    );
    let delay = e.info().decimator_delay;
    for b in &blocks {
        assert!(b.valid.iter().all(|v| *v));
        let t = (b.first_sample as f64 - delay) * 1e6;
        assert_eq!(b.t0_ns, T0 as i64 + t.round() as i64);
    }
    let k = e.counters();
    assert_eq!((k.samples, k.blocks, k.malformed_total()), (230_000, 4, 0));
    // With an input scale, the acceleration stays m/s^2 and the details are of the scaled
    // acceleration, bit for bit.
    let mut cfg = EngineConfig::new(Source::Capture(path.clone()), cal());
    cfg.chain.input_scale = 0.25;
    let mut e = Engine::start(cfg).unwrap();
    assert_eq!(e.info().input_scale, 0.25);
    let (acc, det) = joined(&drain(&mut e));
    let (_, scaled_det) = by_hand(&c, 0.25);
    assert_eq!(acc, ref_acc);
    assert_eq!(det, scaled_det);
    assert_ne!(det, ref_det);
    std::fs::remove_file(path).unwrap();
}

#[test]
fn udp_loss_and_reorder_are_counted_and_time_stays_aligned() {
    let c = counts(200 * SPF, 2);
    let d = datagrams(&c);
    let mut order: Vec<&[u8]> = Vec::new();
    for (k, g) in d.iter().enumerate() {
        match k {
            50 => continue,           // lost
            80 => order.push(&d[81]), // 81 before 80
            81 => order.push(&d[80]),
            90 => order.extend([&g[..], &g[..]]), // duplicate
            _ => order.push(g),
        }
    }
    let crc_bad = {
        let mut b = d[100].clone();
        b[300] ^= 4;
        b
    };
    order.push(&crc_bad);
    let mut e = Engine::start(EngineConfig::new(
        Source::parse("udp://127.0.0.1:0").unwrap(),
        cal(),
    ))
    .unwrap();
    let port = e.info().local_addr.unwrap().port();
    send(port, &order);
    wait(|| e.counters().datagrams == order.len() as u64);
    e.stop().unwrap();
    let blocks = drain(&mut e);
    let k = e.counters();
    assert_eq!(k.malformed_of(MalformedCause::Crc), 1);
    assert_eq!((k.gaps, k.gap_datagrams, k.gap_samples), (1, 1, SPF as u64));
    assert_eq!((k.reordered, k.duplicates, k.late), (1, 1, 0));
    let total: usize = blocks.iter().map(|b| b.len).sum();
    assert_eq!(
        total,
        Decimator::new(1e6, 1e3).unwrap().output_len(c.len() / 16)
    );
    for (i, b) in blocks.iter().enumerate() {
        assert_eq!(b.first_sample, 100 * i as u64);
    }
    let invalid: Vec<usize> = blocks
        .iter()
        .flat_map(|b| b.valid.chunks_exact(6).map(|r| r.iter().all(|v| *v)))
        .enumerate()
        .filter(|(_, ok)| !ok)
        .map(|(i, _)| i)
        .collect();
    // The lost datagram covers samples 12800..13056: outputs 12..13 onwards, for the
    // decimator's support (about 35 outputs).
    assert!(!invalid.is_empty());
    assert!(
        invalid.iter().all(|&i| (12..=50).contains(&i)),
        "{invalid:?}"
    );
}

#[test]
fn recorder_writes_what_it_received_in_order() {
    let c = counts(60 * SPF, 3);
    let d = datagrams(&c);
    let mut order: Vec<&[u8]> = d.iter().map(|v| &v[..]).collect();
    order.swap(10, 11);
    order.insert(
        30,
        b"garbage that is not a frame at all, no, not one bit of it",
    );
    let path = temp("rec.rfbg");
    let mut r = Recorder::start(RecorderConfig::new(
        "127.0.0.1:0".parse().unwrap(),
        path.clone(),
    ))
    .unwrap();
    send(r.local_addr().unwrap().port(), &order);
    wait(|| r.counters().datagrams == order.len() as u64);
    let k = r.stop().unwrap();
    assert_eq!(k.frames_written, d.len() as u64);
    assert_eq!(
        (k.reordered, k.malformed_of(MalformedCause::BadMagic)),
        (1, 1)
    );
    let cap = read_all(std::fs::File::open(&path).unwrap(), OnError::Stop).unwrap();
    assert_eq!(cap.counts, c);
    assert_eq!(cap.stats.sequence.gaps, 0);
    std::fs::remove_file(path).unwrap();
}

#[test]
fn start_errors_name_the_problem() {
    let mut cfg = EngineConfig::new(Source::parse("udp://127.0.0.1:0").unwrap(), cal());
    cfg.queue_blocks = 0;
    let err = Engine::start(cfg).err().unwrap();
    assert!(
        matches!(
            err,
            EngineError::Config {
                field: "queue_blocks",
                ..
            }
        ),
        "{err}"
    );
    let taken = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap();
    let err = Engine::start(EngineConfig::new(Source::Udp(addr), cal()))
        .err()
        .unwrap();
    assert!(err.to_string().contains(&format!("udp://{addr}")), "{err}");
    let err = Engine::start(EngineConfig::new(
        Source::Capture(temp("does-not-exist.rfbg")),
        cal(),
    ))
    .err()
    .unwrap();
    assert!(err.to_string().contains("opening capture"), "{err}");
    assert!(Source::parse("tcp://x:1").is_err());
    assert!(railfbg_engine::Pace::parse("fast").is_err());
}
