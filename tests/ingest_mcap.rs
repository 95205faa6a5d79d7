//! The ROS 2 MCAP robot reader against writers it shares no code with: bags written by the
//! Python `rosbags` package (`tests/python/write_rosbags_mcap.py`), and the RTDE CSV of the
//! same robot stream in the committed fixture.

mod common;

use std::path::Path;
use std::process::Command;

use arthrocut::ingest::case::McapTopics;
use arthrocut::ingest::case_streams::{Case, read_streams};
use arthrocut::ingest::mcap_robot::McapRobotReader;
use arthrocut::ingest::stream::{StreamReader, TimeSource};
use common::*;
use serde::Deserialize;

#[derive(Deserialize)]
struct Expected {
    t_ns: Vec<i64>,
    joint_names: Vec<String>,
    q: Vec<Vec<f64>>,
    qd: Vec<Vec<f64>>,
    tau: Vec<Vec<f64>>,
    tcp_mm: Vec<[f64; 3]>,
    tcp_wxyz: Vec<[f64; 4]>,
}

fn write_bag(dir: &Path, variant: &str) -> Expected {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/write_rosbags_mcap.py");
    let out = Command::new(python())
        .arg(script)
        .arg(dir)
        .arg(variant)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "rosbags writer failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&std::fs::read(dir.join("expected.json")).unwrap()).unwrap()
}

fn max_abs(a: impl IntoIterator<Item = f64>, b: impl IntoIterator<Item = f64>) -> f64 {
    a.into_iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Equal element for element up to 2 ulp (serde_json's float parsing is not exactly
/// round-trip), reporting the first difference rather than both vectors.
fn same_bits(what: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let close = |a: f64, b: f64| (a - b).abs() <= 2.0 * f64::EPSILON * b.abs().max(1e-300);
    if let Some(k) = (0..got.len()).find(|&k| !close(got[k], want[k])) {
        panic!(
            "{what}[{k}] (sample {}, joint {}): got {}, want {}",
            k / 6,
            k % 6,
            got[k],
            want[k]
        );
    }
}

fn check_against(variant: &str, tcp_pose: &str, tcp_frame: Option<&str>) {
    let tmp = tempdir();
    let want = write_bag(tmp.path(), variant);
    let reader = McapRobotReader::new(McapTopics {
        joint_states: "/joint_states".into(),
        tcp_pose: tcp_pose.into(),
        tcp_frame: tcp_frame.map(str::to_string),
    });
    let (got, report) = reader
        .read_with_report(&tmp.path().join("bag/bag.mcap"))
        .unwrap();

    assert_eq!(got.time_source, Some(TimeSource::HeaderStamp));
    assert_eq!(got.joint_names, want.joint_names);
    assert_eq!(got.t_dev_ns, want.t_ns, "header stamps, exactly");
    assert_eq!(report.joint_messages, want.t_ns.len());
    assert_eq!(report.tcp_matched, want.t_ns.len());
    // CDR carries the float64s bit for bit, and the joint order is undone per message.
    same_bits("q", &got.q_rad, &want.q.concat());
    same_bits("qd", &got.qd_rad_s, &want.qd.concat());
    same_bits("tau", &got.tau_nm, &want.tau.concat());
    let dp = max_abs(
        got.tcp_translation_mm.iter().flatten().copied(),
        want.tcp_mm.iter().flatten().copied(),
    );
    let dq = max_abs(
        got.tcp_rotation_wxyz.iter().flatten().copied(),
        want.tcp_wxyz.iter().flatten().copied(),
    );
    eprintln!(
        "{variant}: {} samples; TCP worst |Δp| {dp:.2e} mm, |Δq| {dq:.2e}",
        got.len()
    );
    assert!(dp < 1e-9, "TCP position off by {dp} mm");
    assert!(dq < 1e-12, "TCP rotation off by {dq}");
}

#[test]
fn reads_a_rosbags_bag_with_tf() {
    check_against("tf", "/tf", Some("tool0"));
}

#[test]
fn reads_a_rosbags_bag_with_pose_stamped() {
    check_against("pose", "/tcp_pose", None);
}

#[test]
fn a_tf_topic_with_several_transforms_needs_the_tcp_frame() {
    let tmp = tempdir();
    write_bag(tmp.path(), "tf");
    let reader = McapRobotReader::new(McapTopics {
        joint_states: "/joint_states".into(),
        tcp_pose: "/tf".into(),
        tcp_frame: None,
    });
    let e = reader
        .read(&tmp.path().join("bag/bag.mcap"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("bag.mcap") && e.contains("tcp_frame"), "{e}");
}

#[test]
fn rtde_csv_and_mcap_give_the_same_robot_samples() {
    let s = read_streams(&Case::open(&fixture()).unwrap()).unwrap();
    let csv = s.robot.as_ref().unwrap();
    let mcap = s.robot_mcap.as_ref().unwrap();
    assert_eq!(
        mcap.t_dev_ns, csv.t_dev_ns,
        "same controller cycles, same device stamps"
    );
    assert_eq!(mcap.joints(), csv.joints());
    // The CSV prints 7 decimals: values agree to its rounding (½·10⁻⁷), TCP metres → mm.
    let dq = max_abs(mcap.q_rad.iter().copied(), csv.q_rad.iter().copied());
    let dqd = max_abs(mcap.qd_rad_s.iter().copied(), csv.qd_rad_s.iter().copied());
    let dtau = max_abs(mcap.tau_nm.iter().copied(), csv.tau_nm.iter().copied());
    let dp = max_abs(
        mcap.tcp_translation_mm.iter().flatten().copied(),
        csv.tcp_translation_mm.iter().flatten().copied(),
    );
    let drot = max_abs(
        mcap.tcp_rotation_wxyz.iter().flatten().copied(),
        csv.tcp_rotation_wxyz.iter().flatten().copied(),
    );
    eprintln!(
        "{} samples: |Δq| {dq:.1e} rad, |Δq̇| {dqd:.1e} rad/s, |Δτ| {dtau:.1e} N·m, |Δp| {dp:.1e} mm, |Δquat| {drot:.1e}",
        csv.len()
    );
    assert!(
        dq <= 5.1e-8 && dqd <= 5.1e-8 && dtau <= 5.1e-8,
        "{dq} {dqd} {dtau}"
    );
    assert!(dp <= 5.1e-5, "{dp}");
    assert!(drot < 1e-6, "{drot}");
}

/// Issue 19, finding 8: `/tf` whose messages carry one transform each, of two child frames,
/// and no `tcp_frame`: the error named a duplicate stamp. Now it names the child frames and
/// the setting that chooses; with `tcp_frame` set the bag reads exactly.
#[test]
fn tf_with_several_child_frames_names_them_and_the_setting() {
    let tmp = tempdir();
    let want = write_bag(tmp.path(), "tf-split");
    let bag = tmp.path().join("bag/bag.mcap");
    let topics = |frame: Option<&str>| McapTopics {
        joint_states: "/joint_states".into(),
        tcp_pose: "/tf".into(),
        tcp_frame: frame.map(str::to_string),
    };
    let e = McapRobotReader::new(topics(None))
        .read_with_report(&bag)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("base, tool0") && e.contains("tcp_frame") && !e.contains("duplicate stamp"),
        "{e}"
    );
    let (got, _) = McapRobotReader::new(topics(Some("tool0")))
        .read_with_report(&bag)
        .unwrap();
    assert_eq!(got.t_dev_ns, want.t_ns);
}

fn fixture_topics() -> McapTopics {
    McapTopics {
        joint_states: "/joint_states".into(),
        tcp_pose: "/tcp_pose".into(),
        tcp_frame: None,
    }
}

/// Issue 19, finding 6: MCAP with lz4 chunks (valid MCAP: writers offer lz4 and zstd) was
/// refused. The fixture's recording rewritten by the independent `mcap` writer with lz4
/// chunks reads to the same samples, bit for bit.
#[test]
fn lz4_chunks_from_an_independent_writer_read_like_zstd_ones() {
    let tmp = tempdir();
    let src = fixture().join("robot/robot.mcap");
    let dst = tmp.path().join("lz4.mcap");
    let (ok, out) = run_python(
        "recompress_mcap.py",
        &[src.as_os_str(), dst.as_os_str(), "lz4".as_ref()],
    );
    assert!(ok, "{out}");
    // The chunks really are lz4.
    let bytes = std::fs::read(&dst).unwrap();
    let mut compressions = std::collections::BTreeSet::new();
    for r in mcap::read::LinearReader::new(&bytes).unwrap() {
        if let mcap::records::Record::Chunk { header, .. } = r.unwrap() {
            compressions.insert(header.compression);
        }
    }
    assert_eq!(compressions, ["lz4".to_string()].into());
    let reader = McapRobotReader::new(fixture_topics());
    let (a, _) = reader.read_with_report(&src).unwrap();
    let (b, _) = reader.read_with_report(&dst).unwrap();
    assert_eq!(a.t_dev_ns, b.t_dev_ns);
    same_bits("q", &b.q_rad, &a.q_rad);
    same_bits("tau", &b.tau_nm, &a.tau_nm);
    assert_eq!(a.tcp_translation_mm, b.tcp_translation_mm);
}

/// Issue 19, finding 6: compressed message payloads gave "unknown CDR encapsulation 28 b5".
/// Those bytes are the zstd magic, and the message now says so.
#[test]
fn compressed_message_payloads_are_named() {
    let tmp = tempdir();
    let dst = tmp.path().join("payloads.mcap");
    let src = fixture().join("robot/robot.mcap");
    let (ok, out) = run_python(
        "recompress_mcap.py",
        &[src.as_os_str(), dst.as_os_str(), "zstd-payloads".as_ref()],
    );
    assert!(ok, "{out}");
    let e = McapRobotReader::new(fixture_topics())
        .read_with_report(&dst)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("zstd-compressed") && e.contains("payloads.mcap"),
        "{e}"
    );
}

/// One TCP entry as `mcap-protobuf-support` decoded it (`tests/python/decode_protobuf_mcap.py`).
#[derive(Deserialize)]
struct PyPose {
    t_ns: i64,
    child: Option<String>,
    p: [f64; 3],
    q: [f64; 4],
}

/// Issue 19, finding 7: the Foxglove SDK's default channels write protobuf (schema = a
/// `FileDescriptorSet`), which was refused. An MCAP written by the official `foxglove-sdk`
/// with its PoseInFrame, FrameTransform and FrameTransforms channels reads to the values the
/// writer logged, and to what `mcap-protobuf-support` (Google's protobuf runtime) decodes from
/// the same file, on each of the three TCP topics.
#[test]
fn reads_the_foxglove_sdk_protobuf_channels() {
    let tmp = tempdir();
    let (ok, out) = run_python("write_foxglove_mcap.py", &[tmp.path().as_os_str()]);
    assert!(ok, "foxglove-sdk writer failed:\n{out}");
    let want: Expected =
        serde_json::from_slice(&std::fs::read(tmp.path().join("expected.json")).unwrap()).unwrap();
    let file = tmp.path().join("foxglove.mcap");
    let decoded = tmp.path().join("decoded.json");
    let (ok, out) = run_python(
        "decode_protobuf_mcap.py",
        &[file.as_os_str(), decoded.as_os_str()],
    );
    assert!(ok, "mcap-protobuf-support decoding failed:\n{out}");
    let py: std::collections::BTreeMap<String, Vec<PyPose>> =
        serde_json::from_slice(&std::fs::read(&decoded).unwrap()).unwrap();

    for (topic, frame) in [
        ("/tcp_pose", None),
        ("/tcp_transform", None),
        ("/tf", Some("tool0")),
    ] {
        let reader = McapRobotReader::new(McapTopics {
            joint_states: "/joint_states".into(),
            tcp_pose: topic.into(),
            tcp_frame: frame.map(str::to_string),
        });
        let (got, report) = reader.read_with_report(&file).unwrap();
        assert_eq!(got.time_source, Some(TimeSource::HeaderStamp));
        assert_eq!(got.t_dev_ns, want.t_ns, "{topic}: stamps, exactly");
        assert_eq!(got.joint_names, want.joint_names);
        same_bits("q", &got.q_rad, &want.q.concat());
        assert_eq!(report.tcp_samples, want.t_ns.len(), "{topic}");
        assert_eq!(report.tcp_matched, want.t_ns.len(), "{topic}");

        // Against the values the test logged through the SDK.
        let dp = max_abs(
            got.tcp_translation_mm.iter().flatten().copied(),
            want.tcp_mm.iter().flatten().copied(),
        );
        let dq = max_abs(
            got.tcp_rotation_wxyz.iter().flatten().copied(),
            want.tcp_wxyz.iter().flatten().copied(),
        );
        // Against mcap-protobuf-support's decoding of the same file, TCP entries only.
        let theirs: Vec<&PyPose> = py[topic]
            .iter()
            .filter(|e| frame.is_none_or(|f| e.child.as_deref() == Some(f)))
            .collect();
        assert_eq!(theirs.len(), got.len(), "{topic}");
        let mut dp_py = 0.0f64;
        let mut dq_py = 0.0f64;
        for (k, e) in theirs.iter().enumerate() {
            assert_eq!(e.t_ns, got.t_dev_ns[k], "{topic} sample {k}");
            let mm = e.p.map(|m| m * 1000.0);
            dp_py = dp_py.max(max_abs(mm, got.tcp_translation_mm[k]));
            let n = e.q.iter().map(|x| x * x).sum::<f64>().sqrt();
            let wxyz = [e.q[3] / n, e.q[0] / n, e.q[1] / n, e.q[2] / n];
            dq_py = dq_py.max(max_abs(wxyz, got.tcp_rotation_wxyz[k]));
        }
        eprintln!(
            "{topic}: {} samples; vs written |Δp| {dp:.2e} mm, |Δq| {dq:.2e}; \
             vs mcap-protobuf-support |Δp| {dp_py:.2e} mm, |Δq| {dq_py:.2e}",
            got.len()
        );
        assert!(dp < 1e-9 && dq < 1e-12, "{topic}: {dp} mm, {dq}");
        assert_eq!(
            dp_py, 0.0,
            "{topic}: the same doubles as mcap-protobuf-support"
        );
        assert!(dq_py <= 1e-15, "{topic}: {dq_py}");
    }

    // Two transforms per /tf message and no tcp_frame: the error says which setting chooses.
    let e = McapRobotReader::new(McapTopics {
        joint_states: "/joint_states".into(),
        tcp_pose: "/tf".into(),
        tcp_frame: None,
    })
    .read(&file)
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("foxglove.mcap") && e.contains("tcp_frame"),
        "{e}"
    );
}
