//! Shared harness for the integration tests: run the `arthrocut` binary, make temporary
//! folders, and small readers for the case files used to check the generator's physics.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use arthrocut::geom::Pose;
use nalgebra::{Quaternion, Translation3, UnitQuaternion};

/// The seed of the committed `fixtures/tiny` case.
pub const FIXTURE_SEED: u64 = 7;

/// Path of the committed tiny case.
pub fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny")
}

/// Output of one CLI run.
pub struct Run {
    /// Exit status was success.
    pub ok: bool,
    /// Standard output.
    pub stdout: String,
    /// Standard error.
    pub stderr: String,
}

/// Runs the `arthrocut` binary with `args`.
pub fn arthrocut(args: &[&str]) -> Run {
    arthrocut_env(args, &[])
}

/// Runs the `arthrocut` binary with `args` and the environment variables `env` set.
pub fn arthrocut_env(args: &[&str], env: &[(&str, &str)]) -> Run {
    let out = Command::new(env!("CARGO_BIN_EXE_arthrocut"))
        .args(args)
        .envs(env.iter().copied())
        .output()
        .expect("binary runs");
    Run {
        ok: out.status.success(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// Every file below `root` (symbolic links not followed) with its bytes, by relative path;
/// the lock file and empty folders are left out.
pub fn snapshot(root: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut std::collections::BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let e = e.unwrap();
            let t = e.file_type().unwrap();
            let rel = e
                .path()
                .strip_prefix(root)
                .unwrap()
                .to_string_lossy()
                .into_owned();
            if t.is_dir() {
                walk(root, &e.path(), out);
            } else if rel != ".manifest.lock" {
                out.insert(rel, std::fs::read(e.path()).unwrap_or_default());
            }
        }
    }
    let mut m = std::collections::BTreeMap::new();
    walk(root, root, &mut m);
    m
}

/// A copy of the fixture at `to` with case id `id` (and `subject` when given).
pub fn fixture_copy(to: &Path, id: &str, subject: Option<&str>) -> PathBuf {
    copy_dir(&fixture(), to);
    let toml = to.join("case.toml");
    let text = std::fs::read_to_string(&toml).unwrap();
    let mut text = text.replace("case_id = \"AC-B3B6369F\"", &format!("case_id = \"{id}\""));
    if let Some(s) = subject {
        text = text.replacen("knee_side", &format!("subject = \"{s}\"\nknee_side"), 1);
    }
    std::fs::write(&toml, text).unwrap();
    to.to_path_buf()
}

/// A temporary folder removed at the end of the test.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("arthrocut-test-")
        .tempdir()
        .expect("temp dir")
}

/// Generates the tiny case of the fixture seed into `out`, with extra `synth` flags.
pub fn synth_tiny(out: &Path, extra: &[&str]) {
    let seed = FIXTURE_SEED.to_string();
    let mut args = vec![
        "synth",
        "--out",
        out.to_str().unwrap(),
        "--profile",
        "tiny",
        "--seed",
        &seed,
    ];
    args.extend_from_slice(extra);
    let r = arthrocut(&args);
    assert!(r.ok, "synth failed: {}", r.stderr);
}

/// A noise-free tiny case generated once per test binary.
pub fn noise_free_case() -> &'static Path {
    static CASE: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, p) = CASE.get_or_init(|| {
        let dir = tempdir();
        let case = dir.path().join("case");
        synth_tiny(&case, &["--noise-free"]);
        (dir, case)
    });
    p
}

/// One tool's row in an NDI Track CSV.
#[derive(Debug, Clone)]
pub struct NdiSample {
    /// Frame counter.
    pub frame: u64,
    /// `Time [sec]` as integer ns.
    pub t_dev_ns: i64,
    /// Tool name from the Port cell.
    pub tool: String,
    /// State text.
    pub state: String,
    /// Pose when the state is OK.
    pub pose: Option<Pose>,
}

fn parse_time_ns(s: &str) -> i64 {
    let (a, b) = s.split_once('.').unwrap_or((s, "0"));
    let frac = format!("{b:0<9}");
    a.parse::<i64>().unwrap() * 1_000_000_000 + frac[..9].parse::<i64>().unwrap()
}

/// Minimal NDI Track CSV reader for tests (the pipeline's reader lives in `ingest`).
pub fn read_ndi(path: &Path) -> Vec<NdiSample> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.split("\r\n").filter(|l| !l.is_empty());
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let starts: Vec<usize> = header
        .iter()
        .enumerate()
        .filter(|(_, c)| c.starts_with("Port "))
        .map(|(i, _)| i)
        .collect();
    let mut out = Vec::new();
    for line in lines {
        let c: Vec<&str> = line.split(',').collect();
        assert_eq!(c.len(), header.len(), "row width");
        for &s in &starts {
            let tool = c[s]
                .split(": ")
                .nth(1)
                .unwrap()
                .split("  s/n")
                .next()
                .unwrap()
                .to_string();
            let num = |k: usize| c[s + k].parse::<f64>().unwrap();
            let state = c[s + 4].to_string();
            let pose = (state == "OK").then(|| {
                let q = UnitQuaternion::from_quaternion(Quaternion::new(
                    num(5),
                    num(6),
                    num(7),
                    num(8),
                ));
                Pose::from_parts(Translation3::new(num(9), num(10), num(11)), q)
            });
            out.push(NdiSample {
                frame: c[s + 1].parse().unwrap(),
                t_dev_ns: parse_time_ns(c[s + 2]),
                tool,
                state,
                pose,
            });
        }
    }
    out
}

/// One RTDE row: timestamp (ns), actual_q, TCP pose (mm, rotation vector).
#[derive(Debug, Clone)]
pub struct RtdeRow {
    /// Controller time, ns.
    pub t_dev_ns: i64,
    /// actual_q.
    pub q: [f64; 6],
    /// actual_TCP_pose: x, y, z (mm) and rotation vector (rad).
    pub tcp: [f64; 6],
    /// actual_digital_output_bits.
    pub digital_out: u32,
}

/// Minimal RTDE CSV reader for tests.
pub fn read_rtde(path: &Path) -> Vec<RtdeRow> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(' ').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("column {name}"))
    };
    let q0 = col("actual_q_0");
    let p0 = col("actual_TCP_pose_0");
    let dout = col("actual_digital_output_bits");
    lines
        .map(|l| {
            let c: Vec<&str> = l.split(' ').collect();
            let f = |i: usize| c[i].parse::<f64>().unwrap();
            let mut tcp: [f64; 6] = std::array::from_fn(|i| f(p0 + i));
            for v in &mut tcp[..3] {
                *v *= 1000.0;
            }
            RtdeRow {
                t_dev_ns: parse_time_ns(c[0]),
                q: std::array::from_fn(|i| f(q0 + i)),
                tcp,
                digital_out: c[dout].parse().unwrap(),
            }
        })
        .collect()
}

/// Every file below `root`, relative, sorted.
pub fn tree(root: &Path) -> Vec<PathBuf> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    let mut v = Vec::new();
    walk(root, root, &mut v);
    v.sort();
    v
}

/// The Python with `tests/python/requirements.txt` (`ARTHROCUT_PYTHON`, else `.venv`).
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("ARTHROCUT_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(
        venv.exists(),
        "the Python readers are not installed: run `bash tests/run.sh` (README's test command), \
         or set ARTHROCUT_PYTHON to a Python with tests/python/requirements.txt"
    );
    venv
}

/// Generates a synthetic case at `dir/name` through the CLI and returns its path.
pub fn synth_case(dir: &Path, name: &str, profile: &str, seed: &str, noise_free: bool) -> PathBuf {
    let case = dir.join(name);
    let mut args = vec![
        "synth",
        "--out",
        case.to_str().unwrap(),
        "--profile",
        profile,
        "--seed",
        seed,
    ];
    if noise_free {
        args.push("--noise-free");
    }
    let r = arthrocut(&args);
    assert!(r.ok, "synth failed: {}", r.stderr);
    case
}

/// Copies the folder tree `from` to `to`.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

/// Runs `tests/python/<script>` with `args` under [`python`]; returns whether it succeeded and
/// its stdout followed by its stderr.
pub fn run_python(script: &str, args: &[&std::ffi::OsStr]) -> (bool, String) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new(python())
        .arg(root.join("tests/python").join(script))
        .args(args)
        .output()
        .expect("python runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

/// The values of a reference grid (`reference_lps`, `reference_dims`, voxels i fastest) at the
/// voxels of another grid (`lps`, `dims`), by world position: `reference⁻¹ · ours` must be a
/// signed permutation with an integer shift (the same grid, perhaps flipped or reordered, as
/// dcm2niix and the slice sort reorder slices), checked within 1e-4 voxel.
#[allow(dead_code)]
pub fn values_on_grid(
    what: &str,
    lps: &nalgebra::Matrix4<f64>,
    dims: [usize; 3],
    reference_lps: &nalgebra::Matrix4<f64>,
    reference_dims: [usize; 3],
    reference: &[f32],
) -> Vec<f32> {
    let m = reference_lps.try_inverse().unwrap() * lps;
    let off = (m - m.map(f64::round)).abs().max();
    assert!(
        off < 1e-4,
        "{what}: not the reference's grid (off by {off} voxel): {m}"
    );
    let m = m.map(f64::round);
    let [ni, nj, nk] = dims;
    let [ri, rj, rk] = reference_dims;
    let mut out = Vec::with_capacity(ni * nj * nk);
    for k in 0..nk {
        for j in 0..nj {
            for i in 0..ni {
                let p = m * nalgebra::Vector4::new(i as f64, j as f64, k as f64, 1.0);
                let (x, y, z) = (p[0] as usize, p[1] as usize, p[2] as usize);
                assert!(
                    x < ri && y < rj && z < rk,
                    "{what}: voxel outside the reference"
                );
                out.push(reference[x + ri * (y + rj * z)]);
            }
        }
    }
    out
}
