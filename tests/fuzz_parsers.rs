//! Deterministic, time-bounded mutational fuzzing of every input parser (issue 18): RTDE CSV,
//! NDI CSV, canonical tracking CSV, PLUS sequence headers, MCAP robot logs, DICOM series,
//! NIfTI, the RGB-D frame index with its PNGs, PNG cleaning, the console log and the case
//! contract (`case.toml`, `plan.json`, `registration.json`).
//!
//! Each test first replays every file of `tests/fuzz_corpus/<parser>/` unmutated, then
//! mutates those seeds (bit flips, interesting bytes, span insertion / deletion / duplication,
//! truncation, splicing two seeds, numbers replaced by extremes, extreme little- and
//! big-endian integers at random offsets, line shuffles) and calls the parser's library
//! entry point on each input. `Err` is fine; a panic is a failure. Hangs are caught by a
//! watchdog that aborts the process after `ARTHROCUT_FUZZ_HANG_SECS` (default 60) seconds in
//! one call. Header-declared sizes are bounded with the readers' own limits
//! (`VolumeLimits`, `PngLimits`) set small, so a mutated size field cannot exhaust memory.
//!
//! Bounds: each test runs `ARTHROCUT_FUZZ_SECS` seconds (default 2) or
//! `ARTHROCUT_FUZZ_ITERS` iterations (default 100000), whichever comes first. The RNG seed is
//! fixed (`ARTHROCUT_FUZZ_SEED`, default 0x4152544852_4f4355) and every iteration's input
//! depends only on the seed, the parser and the iteration number, so a failure reported as
//! "seed S iteration I" is reproduced by the same seed. Run longer with
//!
//! ```text
//! ARTHROCUT_FUZZ_SECS=600 cargo test --release --test fuzz_parsers -- --nocapture
//! ```
//!
//! Every panicking (or hanging) input is written to `target/fuzz-crashes/` as
//! `<parser>-<seed>-<iteration>--<seed file>` (`/` in the seed file's path as `~`). Copy it
//! into `tests/fuzz_corpus/<parser>/` to keep it as a regression seed: the part after `--`
//! names the file it stands for (e.g. `IM00002.dcm`, `color~023472.png`).

use std::fs;
use std::io::Write as _;
use std::panic::{self, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use arthrocut::ingest::case::{CaseManifest, McapTopics};
use arthrocut::ingest::console::read_console_from;
use arthrocut::ingest::dicom::{DicomSeriesReader, read_dicom_series, scan_dicom_folder};
use arthrocut::ingest::mcap_robot::McapRobotReader;
use arthrocut::ingest::ndi::{NdiCsvReader, read_ndi_csv};
use arthrocut::ingest::nifti::{read_nifti, read_nifti_header};
use arthrocut::ingest::plus::{PlusSequenceReader, read_plus_sequence};
use arthrocut::ingest::png_clean::{PngLimits, clean_png, read_clean_png};
use arthrocut::ingest::preop::{PreopTolerances, read_plan, read_registration};
use arthrocut::ingest::rgbd::{RgbdReader, decode_color_rgb8, decode_depth_mm};
use arthrocut::ingest::rtde::RtdeCsvReader;
use arthrocut::ingest::tracking_csv::{TrackingCsvReader, read_tracking_csv};
use arthrocut::ingest::volume::VolumeLimits;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const DEFAULT_SEED: u64 = 0x4152_5448_524f_4355;
/// Largest mutated input, bytes.
const MAX_INPUT: usize = 512 << 10;
/// Voxel cap for the imaging readers while fuzzing (a mutated dim field must not allocate
/// gigabytes; the default `VolumeLimits` allow 2³¹ voxels).
const FUZZ_VOLUME_LIMITS: VolumeLimits = VolumeLimits {
    max_voxels: 1 << 22,
};
const FUZZ_PNG_LIMITS: PngLimits = PngLimits {
    max_file_bytes: 4 << 20,
    max_decoded_bytes: 16 << 20,
};

fn env_num<T: std::str::FromStr>(name: &str, default: T) -> T {
    match std::env::var(name) {
        Ok(v) => {
            let v = v.trim();
            let parsed = match v.strip_prefix("0x") {
                Some(hex) => u64::from_str_radix(hex, 16)
                    .ok()
                    .and_then(|n| n.to_string().parse().ok()),
                None => v.parse().ok(),
            };
            parsed.unwrap_or_else(|| panic!("{name}={v:?} is not a number"))
        }
        Err(_) => default,
    }
}

fn manifest_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn crash_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| manifest_dir().join("target"));
    target.join("fuzz-crashes")
}

/// Whether the format is text (numbers and line structure matter) or binary.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Text,
    Binary,
}

/// One seed: the file it stands for (path relative to the parser's folder) and its bytes.
#[derive(Clone)]
struct Seed {
    target: String,
    bytes: Vec<u8>,
}

/// The corpus of `parser`: base files (their own relative path) and regression seeds
/// (`…--<target>`, `~` for `/`), sorted by file name.
fn corpus(parser: &str) -> (Vec<Seed>, Vec<Seed>) {
    fn walk(dir: &Path, root: &Path, out: &mut Vec<PathBuf>) {
        let mut entries: Vec<_> = fs::read_dir(dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .map(|e| e.unwrap().path())
            .collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, root, out);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    let root = manifest_dir().join("tests/fuzz_corpus").join(parser);
    let mut files = Vec::new();
    walk(&root, &root, &mut files);
    let (mut base, mut regress) = (Vec::new(), Vec::new());
    for rel in files {
        let bytes = fs::read(root.join(&rel)).unwrap();
        let name = rel.to_string_lossy().replace('\\', "/");
        match name.rsplit_once("--") {
            Some((_, target)) => regress.push(Seed {
                target: target.replace('~', "/"),
                bytes,
            }),
            None => base.push(Seed {
                target: name,
                bytes,
            }),
        }
    }
    assert!(!base.is_empty(), "no seeds in {}", root.display());
    (base, regress)
}

// ---------------------------------------------------------------------------------------
// Mutations
// ---------------------------------------------------------------------------------------

const INTERESTING_BYTES: &[u8] = &[
    0, 0xff, 0x7f, 0x80, 0x01, 0xfe, b'-', b'.', b'e', b'E', b',', b'\n', b'\r', b' ', b'\t', b'"',
    b'0', b'9', b'#', b'=', b':', b'{', b'}', b'[', b']',
];

const NUMBER_TOKENS: &[&str] = &[
    "1e308",
    "-1e308",
    "1e309",
    "-0",
    "-0.0",
    "NaN",
    "nan",
    "inf",
    "-inf",
    "Infinity",
    "18446744073709551616",
    "18446744073709551615",
    "9223372036854775807",
    "-9223372036854775808",
    "9223372036854775808",
    "4294967296",
    "4294967295",
    "2147483648",
    "-2147483649",
    "65536",
    "0",
    "1",
    "-1",
    "1e-320",
    "5e-324",
    "0.000000000000000000000000000001",
    "99999999999999999999999999999999999999",
    "1.7976931348623157e308",
    "0x10",
    "1e",
    ".",
    "-",
    "",
    "1.2.3",
    "00000000000000000000000000000000001",
];

const INSERT_TOKENS: &[&str] = &[
    ",", ",,,,", "\n", "\r\n", "\n\n", "\"", "\\", "NaN", "1e308", "-", " ", "\t", "\u{feff}", "é",
    "\u{0}", "=", " = ", ":=", "{", "}", "[", "]", "null", "true", "[[", "]]",
];

const EXTREME_INTS: &[u64] = &[
    0,
    1,
    2,
    0x7f,
    0x80,
    0xff,
    0x100,
    0x7fff,
    0x8000,
    0xffff,
    0x1_0000,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_fffe,
    0xffff_ffff,
    0x1_0000_0000,
    1 << 40,
    0x7fff_ffff_ffff_ffff,
    0x8000_0000_0000_0000,
    u64::MAX,
];

fn numeric_span(data: &[u8], from: usize) -> Option<(usize, usize)> {
    let is_num = |b: u8| b.is_ascii_digit() || matches!(b, b'.' | b'e' | b'E' | b'+' | b'-');
    let d = from + data[from..].iter().position(u8::is_ascii_digit)?;
    let mut a = d;
    while a > 0 && is_num(data[a - 1]) {
        a -= 1;
    }
    let mut b = d;
    while b < data.len() && is_num(data[b]) {
        b += 1;
    }
    Some((a, b))
}

fn line_spans(data: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut a = 0;
    for (i, &c) in data.iter().enumerate() {
        if c == b'\n' {
            out.push((a, i + 1));
            a = i + 1;
        }
    }
    if a < data.len() {
        out.push((a, data.len()));
    }
    out
}

fn span_len(rng: &mut ChaCha8Rng, max: usize) -> usize {
    if max == 0 {
        return 0;
    }
    let cap = match rng.random_range(0..10) {
        0 => max,
        1..=3 => 256,
        _ => 16,
    };
    rng.random_range(1..=cap.min(max))
}

/// One mutation of `data` in place; `pool` is the whole corpus (for splicing).
fn mutate_once(rng: &mut ChaCha8Rng, data: &mut Vec<u8>, pool: &[Seed], kind: Kind) {
    let n = data.len();
    let pos = |rng: &mut ChaCha8Rng, n: usize| if n == 0 { 0 } else { rng.random_range(0..n) };
    // Text formats get mostly token and line operations; binary ones mostly integers.
    let op = match kind {
        Kind::Text => {
            [0, 1, 1, 2, 3, 4, 5, 6, 7, 7, 7, 7, 9, 9, 9, 10, 10, 8][rng.random_range(0..18)]
        }
        Kind::Binary => [0, 0, 1, 1, 2, 3, 4, 5, 6, 7, 8, 8, 8, 8, 8, 10][rng.random_range(0..16)],
    };
    match op {
        0 if n > 0 => {
            let p = pos(rng, n);
            data[p] ^= 1 << rng.random_range(0..8);
        }
        1 if n > 0 => {
            let p = pos(rng, n);
            data[p] = INTERESTING_BYTES[rng.random_range(0..INTERESTING_BYTES.len())];
        }
        2 => {
            let p = pos(rng, n + 1);
            let len = rng.random_range(1..=16);
            let span: Vec<u8> = (0..len)
                .map(|_| {
                    if rng.random_bool(0.5) {
                        rng.random()
                    } else {
                        INTERESTING_BYTES[rng.random_range(0..INTERESTING_BYTES.len())]
                    }
                })
                .collect();
            data.splice(p..p, span);
        }
        3 if n > 0 => {
            let p = pos(rng, n);
            let len = span_len(rng, n - p);
            data.drain(p..p + len);
        }
        4 if n > 0 => {
            let p = pos(rng, n);
            let len = span_len(rng, n - p);
            let span = data[p..p + len].to_vec();
            let at = pos(rng, n + 1);
            let times = if rng.random_bool(0.1) {
                rng.random_range(2..=32)
            } else {
                1
            };
            for _ in 0..times {
                data.splice(at..at, span.iter().copied());
            }
        }
        5 => data.truncate(pos(rng, n + 1)),
        6 => {
            let other = &pool[rng.random_range(0..pool.len())].bytes;
            let a = pos(rng, n + 1);
            let b = pos(rng, other.len() + 1);
            data.truncate(a);
            data.extend_from_slice(&other[b.min(other.len())..]);
        }
        7 if n > 0 => {
            let from = pos(rng, n);
            if let Some((a, b)) = numeric_span(data, from).or_else(|| numeric_span(data, 0)) {
                let t = NUMBER_TOKENS[rng.random_range(0..NUMBER_TOKENS.len())];
                data.splice(a..b, t.bytes());
            }
        }
        8 if n > 0 => {
            let v = EXTREME_INTS[rng.random_range(0..EXTREME_INTS.len())];
            let v = if rng.random_bool(0.2) {
                v.wrapping_add(rng.random_range(0..4)).wrapping_sub(2)
            } else {
                v
            };
            let width = [1usize, 2, 4, 4, 4, 8][rng.random_range(0..6)];
            // The low `width` bytes of `v`, little-endian (mostly) or big-endian.
            let (le, be) = (v.to_le_bytes(), v.to_be_bytes());
            let bytes = if rng.random_bool(0.8) {
                &le[..width]
            } else {
                &be[8 - width..]
            };
            let p = pos(rng, n);
            let end = (p + width).min(n);
            data[p..end].copy_from_slice(&bytes[..end - p]);
        }
        9 => {
            let lines = line_spans(data);
            if lines.is_empty() {
                return;
            }
            let (a, b) = lines[rng.random_range(0..lines.len())];
            match rng.random_range(0..4) {
                0 => {
                    data.drain(a..b);
                }
                1 => {
                    let l = data[a..b].to_vec();
                    data.splice(b..b, l);
                }
                2 => {
                    let (c, d) = lines[rng.random_range(0..lines.len())];
                    if (c, d) != (a, b) {
                        let (x, y) = if a < c {
                            ((a, b), (c, d))
                        } else {
                            ((c, d), (a, b))
                        };
                        let first = data[x.0..x.1].to_vec();
                        let second = data[y.0..y.1].to_vec();
                        data.splice(y.0..y.1, first);
                        data.splice(x.0..x.1, second);
                    }
                }
                _ => {
                    // Line end variations: drop it, CRLF, CR only.
                    if data[b - 1] == b'\n' {
                        let eol = [&b""[..], b"\r\n", b"\r", b"\n\n"][rng.random_range(0..4)];
                        data.splice(b - 1..b, eol.iter().copied());
                    }
                }
            }
        }
        10 => {
            let p = pos(rng, n + 1);
            let t = INSERT_TOKENS[rng.random_range(0..INSERT_TOKENS.len())];
            data.splice(p..p, t.bytes());
        }
        _ => {
            let p = pos(rng, n + 1);
            data.insert(p, rng.random());
        }
    }
}

fn mutate(rng: &mut ChaCha8Rng, base: &[u8], pool: &[Seed], kind: Kind) -> Vec<u8> {
    let mut data = base.to_vec();
    let ops = [1, 1, 1, 2, 2, 3, 4, 8][rng.random_range(0..8)];
    for _ in 0..ops {
        mutate_once(rng, &mut data, pool, kind);
        data.truncate(MAX_INPUT);
    }
    data
}

/// Recomputes the CRC of every whole chunk of a PNG, so that most mutations get past the
/// CRC check into the chunk, zlib and image decoding.
fn fix_png_crcs(data: &mut [u8]) {
    let mut at = 8;
    while at + 12 <= data.len() {
        let len = u32::from_be_bytes(data[at..at + 4].try_into().unwrap()) as usize;
        let Some(end) = (at + 8).checked_add(len).filter(|&e| e + 4 <= data.len()) else {
            return;
        };
        let crc = crc32fast::hash(&data[at + 4..end]);
        data[end..end + 4].copy_from_slice(&crc.to_be_bytes());
        at = end + 4;
    }
}

// ---------------------------------------------------------------------------------------
// The harness
// ---------------------------------------------------------------------------------------

fn hex_prefix(data: &[u8]) -> String {
    let mut s = String::new();
    for (i, b) in data.iter().take(96).enumerate() {
        if i > 0 && i % 32 == 0 {
            s.push('\n');
        }
        s.push_str(&format!("{b:02x}"));
    }
    if data.len() > 96 {
        s.push_str(&format!("… ({} bytes)", data.len()));
    }
    s
}

fn crash_name(parser: &str, seed: u64, iter: Option<u64>, target: &str) -> String {
    let iter = iter.map_or("replay".to_string(), |i| i.to_string());
    format!("{parser}-{seed:016x}-{iter}--{}", target.replace('/', "~"))
}

fn save_crash(name: &str, data: &[u8]) -> PathBuf {
    let dir = crash_dir();
    let _ = fs::create_dir_all(&dir);
    let path = dir.join(name);
    let _ = fs::write(&path, data);
    path
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(non-string panic payload)".into())
}

/// What the watchdog needs to report a hang.
struct Current {
    /// Milliseconds since the harness start at which the running call began (0: none).
    started_ms: AtomicU64,
    input: Mutex<(String, Vec<u8>)>,
    done: AtomicBool,
}

fn watchdog(parser: &'static str, seed: u64, t0: Instant, cur: Arc<Current>) {
    let hang = Duration::from_secs_f64(env_num("ARTHROCUT_FUZZ_HANG_SECS", 60.0));
    std::thread::spawn(move || {
        while !cur.done.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(200));
            let s = cur.started_ms.load(Ordering::Relaxed);
            if s == 0 {
                continue;
            }
            let now = t0.elapsed().as_millis() as u64;
            if now.saturating_sub(s) > hang.as_millis() as u64 {
                let (label, input) = cur.input.lock().unwrap().clone();
                let path = save_crash(&format!("{parser}-{seed:016x}-hang-{label}"), &input);
                eprintln!(
                    "fuzz {parser}: a call ran longer than {hang:?} (input {label}); saved to {}\n{}",
                    path.display(),
                    hex_prefix(&input)
                );
                let _ = std::io::stderr().flush();
                std::process::abort();
            }
        }
    });
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Replays the corpus of `parser`, then mutates it until the time or iteration budget is
/// spent, calling `run(target, bytes)` on each input; fails listing every panic.
fn fuzz(parser: &'static str, kind: Kind, mut run: impl FnMut(&str, &[u8])) {
    fuzz_with(parser, kind, |_| {}, &mut run);
}

/// [`fuzz`] with `extra` adding seeds derived from the corpus (e.g. decompressed copies).
fn fuzz_with(
    parser: &'static str,
    kind: Kind,
    extra: impl FnOnce(&mut Vec<Seed>),
    run: &mut dyn FnMut(&str, &[u8]),
) {
    let secs: f64 = env_num("ARTHROCUT_FUZZ_SECS", 2.0);
    let max_iters: u64 = env_num("ARTHROCUT_FUZZ_ITERS", 100_000);
    let seed: u64 = env_num("ARTHROCUT_FUZZ_SEED", DEFAULT_SEED);
    let (mut base, regress) = corpus(parser);
    extra(&mut base);
    let mut pool = base.clone();
    pool.extend(regress.iter().cloned());

    let t0 = Instant::now();
    let cur = Arc::new(Current {
        started_ms: AtomicU64::new(0),
        input: Mutex::new((String::new(), Vec::new())),
        done: AtomicBool::new(false),
    });
    watchdog(parser, seed, t0, Arc::clone(&cur));

    let mut crashes: Vec<String> = Vec::new();
    let mut slowest = (Duration::ZERO, String::new());
    let mut check = |iter: Option<u64>, target: &str, data: &[u8]| {
        let label = crash_name(parser, seed, iter, target);
        *cur.input.lock().unwrap() = (label.clone(), data.to_vec());
        cur.started_ms
            .store(t0.elapsed().as_millis() as u64 + 1, Ordering::Relaxed);
        let call = Instant::now();
        let r = panic::catch_unwind(AssertUnwindSafe(|| run(target, data)));
        let took = call.elapsed();
        cur.started_ms.store(0, Ordering::Relaxed);
        if took > slowest.0 {
            slowest = (took, label.clone());
        }
        if took > Duration::from_secs(1) {
            // A slow input (a memory or time bomb): kept for a look, not a failure.
            save_crash(&format!("slow-{label}"), data);
        }
        if let Err(p) = r {
            let path = save_crash(&label, data);
            crashes.push(format!(
                "panic: {}\n  seed {seed:#x}, iteration {}, seed file {target}\n  saved to {}\n  {}",
                panic_message(p.as_ref()),
                iter.map_or("replay".into(), |i| i.to_string()),
                path.display(),
                hex_prefix(data).replace('\n', "\n  ")
            ));
            return true;
        }
        false
    };

    let mut panics = 0usize;
    for s in base.iter().chain(regress.iter()) {
        panics += usize::from(check(None, &s.target, &s.bytes));
    }
    let budget = Duration::from_secs_f64(secs);
    let start = Instant::now();
    let mut iters = 0u64;
    while iters < max_iters && start.elapsed() < budget && panics < 20 {
        let mut rng = ChaCha8Rng::seed_from_u64(splitmix(seed ^ fnv(parser) ^ splitmix(iters)));
        let s = &pool[rng.random_range(0..pool.len())];
        let data = mutate(&mut rng, &s.bytes, &pool, kind);
        panics += usize::from(check(Some(iters), &s.target, &data));
        iters += 1;
    }
    cur.done.store(true, Ordering::Relaxed);
    let el = start.elapsed().as_secs_f64();
    println!(
        "fuzz {parser}: {iters} iterations in {el:.1} s ({:.0}/s), seed {seed:#x}, {} corpus files; slowest call {:.0} ms ({})",
        iters as f64 / el.max(1e-9),
        base.len() + regress.len(),
        slowest.0.as_secs_f64() * 1e3,
        slowest.1
    );
    assert!(
        crashes.is_empty(),
        "fuzz {parser}: {} panicking inputs\n\n{}",
        crashes.len(),
        crashes.join("\n\n")
    );
}

/// A scratch folder; `write` puts one input at its target path in it.
struct Scratch {
    dir: tempfile::TempDir,
}

impl Scratch {
    fn new() -> Self {
        Scratch {
            dir: tempfile::tempdir().unwrap(),
        }
    }

    fn path(&self, target: &str) -> PathBuf {
        self.dir.path().join(target)
    }

    fn write(&self, target: &str, data: &[u8]) -> PathBuf {
        let p = self.path(target);
        if let Some(parent) = p.parent() {
            fs::create_dir_all(parent).unwrap();
        }
        fs::write(&p, data).unwrap();
        p
    }
}

/// A scratch copy of the base corpus of `parser` (a folder input: DICOM, RGB-D).
fn scratch_folder(parser: &str) -> (Scratch, Vec<Seed>) {
    let s = Scratch::new();
    let (base, _) = corpus(parser);
    for seed in &base {
        s.write(&seed.target, &seed.bytes);
    }
    (s, base)
}

// ---------------------------------------------------------------------------------------
// One test per parser
// ---------------------------------------------------------------------------------------

#[test]
fn fuzz_rtde_csv() {
    let s = Scratch::new();
    let reader = RtdeCsvReader::ur_rtde();
    fuzz("rtde_csv", Kind::Text, |_, data| {
        let p = s.write("rtde.csv", data);
        let _ = reader.read_sequential(&p);
        let _ = reader.read_parallel(&p, 3);
    });
}

#[test]
fn fuzz_ndi_csv() {
    let s = Scratch::new();
    let reader = NdiCsvReader::default();
    fuzz("ndi_csv", Kind::Text, |_, data| {
        let p = s.write("ndi_track.csv", data);
        let _ = read_ndi_csv(&p, &reader);
    });
}

#[test]
fn fuzz_tracking_csv() {
    let s = Scratch::new();
    let reader = TrackingCsvReader::default();
    fuzz("tracking_csv", Kind::Text, |_, data| {
        let p = s.write("tracking.csv", data);
        let _ = read_tracking_csv(&p, &reader);
    });
}

#[test]
fn fuzz_plus() {
    let s = Scratch::new();
    let reader = PlusSequenceReader::default();
    fuzz("plus", Kind::Text, |target, data| {
        let p = s.write(target, data);
        let _ = read_plus_sequence(&p, &reader);
    });
}

#[test]
fn fuzz_mcap_robot() {
    let s = Scratch::new();
    let reader = McapRobotReader::new(McapTopics {
        joint_states: "/joint_states".into(),
        tcp_pose: "/tcp_pose".into(),
        tcp_frame: None,
    });
    fuzz("mcap_robot", Kind::Binary, |_, data| {
        let p = s.write("robot.mcap", data);
        let _ = reader.read_with_report(&p);
    });
}

#[test]
fn fuzz_dicom() {
    let (s, base) = scratch_folder("dicom");
    let reader = DicomSeriesReader {
        limits: FUZZ_VOLUME_LIMITS,
        ..DicomSeriesReader::default()
    };
    fuzz("dicom", Kind::Binary, |target, data| {
        // Raw mutations: the reader checks every element length against the file
        // (ingest::dicom_lengths) before dicom-object allocates it.
        let data = data.to_vec();
        s.write(target, &data);
        let _ = scan_dicom_folder(s.dir.path());
        let _ = read_dicom_series(s.dir.path(), &reader);
        // Put the slice back for the next input.
        if let Some(orig) = base.iter().find(|b| b.target == target) {
            s.write(target, &orig.bytes);
        } else {
            let _ = fs::remove_file(s.path(target));
        }
    });
}

#[test]
fn fuzz_nifti() {
    use flate2::{Compression, read::GzDecoder, write::GzEncoder};
    let s = Scratch::new();
    // `.nii.gz` seeds also go in decompressed, so that most mutations reach the header;
    // such inputs are compressed again before they are read.
    let extra = |base: &mut Vec<Seed>| {
        let gz: Vec<Seed> = base
            .iter()
            .filter(|b| b.target.ends_with(".gz"))
            .cloned()
            .collect();
        for g in gz {
            let mut raw = Vec::new();
            std::io::Read::read_to_end(&mut GzDecoder::new(&g.bytes[..]), &mut raw).unwrap();
            base.push(Seed {
                target: g.target,
                bytes: raw,
            });
        }
    };
    fuzz_with("nifti", Kind::Binary, extra, &mut |target, data| {
        let p = if target.ends_with(".gz") && !data.starts_with(&[0x1f, 0x8b]) {
            let mut e = GzEncoder::new(Vec::new(), Compression::fast());
            e.write_all(data).unwrap();
            s.write(target, &e.finish().unwrap())
        } else {
            s.write(target, data)
        };
        let _ = read_nifti_header(&p);
        let _ = read_nifti(&p, &FUZZ_VOLUME_LIMITS);
    });
}

#[test]
fn fuzz_rgbd_index() {
    let (s, base) = scratch_folder("rgbd_index");
    let reader = RgbdReader { check_images: true };
    fuzz("rgbd_index", Kind::Binary, |target, data| {
        let mut data = data.to_vec();
        // Three PNGs in four get valid CRCs (the choice is a function of the input).
        if target.ends_with(".png") && !crc32fast::hash(&data).is_multiple_of(4) {
            fix_png_crcs(&mut data);
        }
        s.write(target, &data);
        if let Ok((index, _)) = reader.read_with_report(s.dir.path()) {
            for f in &index.frames {
                let _ = decode_depth_mm(f, index.depth_scale_m);
                let _ = decode_color_rgb8(f);
            }
        }
        if target.ends_with(".png") {
            let _ = read_clean_png(&s.path(target), &FUZZ_PNG_LIMITS);
        }
        if let Some(orig) = base.iter().find(|b| b.target == target) {
            s.write(target, &orig.bytes);
        }
    });
}

#[test]
fn fuzz_png_clean() {
    fuzz("png_clean", Kind::Binary, |_, data| {
        let _ = clean_png(data, &FUZZ_PNG_LIMITS);
        let mut data = data.to_vec();
        fix_png_crcs(&mut data);
        if let Ok(c) = clean_png(&data, &FUZZ_PNG_LIMITS) {
            // The cleaned PNG must itself pass.
            clean_png(&c.bytes, &FUZZ_PNG_LIMITS).expect("a cleaned PNG cleans again");
        }
    });
}

#[test]
fn fuzz_console() {
    let path = Path::new("console.jsonl");
    fuzz("console", Kind::Text, |_, data| {
        let _ = read_console_from(std::io::Cursor::new(data), path);
    });
}

#[test]
fn fuzz_case_contract() {
    let s = Scratch::new();
    let tol = PreopTolerances::default();
    fuzz("case_contract", Kind::Text, |target, data| {
        let p = s.write(target, data);
        if target.ends_with(".toml") {
            let text = String::from_utf8_lossy(data);
            if let Ok(m) = CaseManifest::from_toml(&text, &p) {
                let _ = m.files.entries();
                // What was accepted serialises and reads back.
                let again = m.to_toml();
                CaseManifest::from_toml(&again, &p).expect("a written manifest reads back");
            }
        } else if target.starts_with("plan") {
            let _ = read_plan(&p, &tol);
        } else {
            let _ = read_registration(&p, &tol);
        }
    });
}
