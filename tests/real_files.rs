//! Issue 19: arthrocut's readers on real public files (`tests/data`, listed with their
//! sources, licences and outcomes in `tests/data/SOURCES.md`). Each file is either read, with
//! the values checked against a reader that shares no code with the crate (pydicom, nibabel,
//! numpy, mcap-python: `tests/python/read_real_streams.py`, `tests/python/real_dicom_values.py`),
//! or refused with the reason asserted on the message.
//!
//! `survey_files_listed_in_env` (ignored) runs the same readers on larger files that are not
//! committed and prints one outcome line per file, for SOURCES.md's second table.

mod common;

use std::path::{Path, PathBuf};

use arthrocut::ingest::case::McapTopics;
use arthrocut::ingest::dicom::{DicomSeriesReader, read_dicom_series};
use arthrocut::ingest::mcap_robot::McapRobotReader;
use arthrocut::ingest::ndi::NdiCsvReader;
use arthrocut::ingest::plus::PlusSequenceReader;
use arthrocut::ingest::rtde::RtdeCsvReader;
use arthrocut::ingest::stream::{PoseStatus, StreamReader, TimeSource, canonical_wxyz};
use arthrocut::ingest::volume::Volume;
use common::*;
use nalgebra::{Matrix3, UnitQuaternion};
use serde_json::Value;

/// `tests/data/<rel>`.
fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

/// Runs `tests/python/<script>` and parses its stdout as JSON.
fn python_json(script: &str, args: &[&std::ffi::OsStr]) -> Value {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new(python())
        .arg(root.join("tests/python").join(script))
        .args(args)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "{script} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

/// Exact decimal seconds text → ns (half-up past the 9th decimal), independently of the
/// crate's decimal parser.
fn seconds_text_to_ns(s: &str) -> i64 {
    let (int, frac) = s.split_once('.').unwrap_or((s, ""));
    let mut digits: Vec<u8> = frac.bytes().map(|b| b - b'0').collect();
    digits.resize(digits.len().max(10), 0);
    let mut ns: i64 = int.parse::<i64>().unwrap() * 1_000_000_000;
    for (k, d) in digits[..9].iter().enumerate() {
        ns += *d as i64 * 10i64.pow(8 - k as u32);
    }
    if digits[9] >= 5 {
        ns += 1;
    }
    ns
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

// ---------------------------------------------------------------------------------------
// PLUS sequence files
// ---------------------------------------------------------------------------------------

/// Reads `rel` with the PLUS reader and checks every transform of every frame against the
/// header as plain Python reads it: tool names, frame order, timestamps (exact ns), statuses,
/// translations (mm) and rotations (as matrices, 1e-9).
fn check_plus(rel: &str, expect_tools: &[(&str, usize)]) {
    let path = data(rel);
    let log = PlusSequenceReader::default()
        .read(&path)
        .unwrap_or_else(|e| panic!("{rel}: {e}"));
    let want = python_json("read_real_streams.py", &["plus".as_ref(), path.as_os_str()]);
    let tools = want["tools"].as_object().unwrap();
    let got_names: Vec<&str> = log.tools.iter().map(|t| t.name.as_str()).collect();
    let mut want_names: Vec<&str> = tools.keys().map(String::as_str).collect();
    let mut sorted_got = got_names.clone();
    sorted_got.sort();
    want_names.sort();
    assert_eq!(sorted_got, want_names, "{rel}: tools");
    let counts: Vec<(&str, usize)> = log
        .tools
        .iter()
        .map(|t| (t.name.as_str(), t.len()))
        .collect();
    let mut counts_sorted = counts.clone();
    counts_sorted.sort();
    let mut expect_sorted = expect_tools.to_vec();
    expect_sorted.sort();
    assert_eq!(counts_sorted, expect_sorted, "{rel}: tools and samples");
    assert_eq!(log.time_source, TimeSource::Column, "{rel}");
    let mut worst_mm = 0.0f64;
    let mut worst_rot = 0.0f64;
    let mut worst_excess = f64::NEG_INFINITY;
    for tool in &log.tools {
        let w = &tools[&tool.name];
        let stamps = w["timestamp"].as_array().unwrap();
        let statuses = w["status"].as_array().unwrap();
        let matrices = w["matrix"].as_array().unwrap();
        assert_eq!(tool.len(), stamps.len(), "{rel} {}", tool.name);
        for k in 0..tool.len() {
            let want_ns = seconds_text_to_ns(stamps[k].as_str().unwrap());
            assert_eq!(tool.t_dev_ns[k], want_ns, "{rel} {} sample {k}", tool.name);
            let st = statuses[k].as_str().unwrap();
            let want_status = if st == "OK" {
                PoseStatus::Ok
            } else {
                PoseStatus::Invalid
            };
            assert_eq!(
                tool.status[k], want_status,
                "{rel} {} sample {k}",
                tool.name
            );
            if !tool.status[k].has_pose() {
                continue;
            }
            let m = f64s(&matrices[k]);
            for a in 0..3 {
                worst_mm = worst_mm.max((tool.translation_mm[k][a] - m[4 * a + 3]).abs());
            }
            let [w0, x, y, z] = tool.rotation_wxyz[k];
            // Finding 10: the one sign convention, whatever the file's matrix gives.
            assert_eq!(
                canonical_wxyz(tool.rotation_wxyz[k]),
                tool.rotation_wxyz[k],
                "{rel} {} sample {k}: w ≥ 0",
                tool.name
            );
            let q = UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w0, x, y, z));
            let r: Matrix3<f64> = q.to_rotation_matrix().into_inner();
            let block = Matrix3::from_fn(|a, b| m[4 * a + b]);
            // The file's block is orthonormal only to its printed digits: the rotation may
            // differ from it by about that defect, and by no more.
            let defect = (block.transpose() * block - Matrix3::identity())
                .abs()
                .max();
            let d = (r - block).abs().max();
            worst_rot = worst_rot.max(d);
            worst_excess = worst_excess.max(d - 2.0 * defect);
        }
    }
    eprintln!(
        "{rel}: {:?} — worst |Δt| {worst_mm:.1e} mm, worst |ΔR| {worst_rot:.1e}",
        counts
    );
    assert!(worst_mm < 1e-9, "{rel}: translation off by {worst_mm} mm");
    assert!(
        worst_excess < 1e-9,
        "{rel}: rotation off by {worst_rot}, more than twice the block's orthonormality defect"
    );
}

/// Finding 10: the same rotation has the same four numbers from every reader. The first
/// rotation of a real PLUS file, written into an NDI Track export as the quaternion of the
/// opposite sign (`−q`, the same rotation), reads back equal to PLUS's, to the last bit of the
/// six decimals NDI prints.
#[test]
fn a_rotation_reads_the_same_from_plus_and_ndi() {
    let plus = PlusSequenceReader::default()
        .read(&data("plus/TestImages/ReferenceToRASCalibration.igs.mha"))
        .unwrap();
    let tool = &plus.tools[0];
    let k = (0..tool.len())
        .find(|&k| tool.status[k].has_pose())
        .unwrap();
    let q = tool.rotation_wxyz[k];
    let neg = q.map(|v| -v);
    // NDI Track's layout: `Tools`, then per tool its port cell, Frame, Face, State, the pose,
    // Error and the marker count.
    let csv = format!(
        "Tools,Port 0x01: A  s/n:S1,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers\n\
         1,Port 0x01: A  s/n:S1,1,1,OK,{:.6},{:.6},{:.6},{:.6},1.000,2.000,3.000,0.1,0\n",
        neg[0], neg[1], neg[2], neg[3]
    );
    let tmp = tempdir();
    let path = tmp.path().join("track.csv");
    std::fs::write(&path, csv).unwrap();
    let ndi = NdiCsvReader::default()
        .read(&path)
        .unwrap_or_else(|e| panic!("NDI export not read: {e}"));
    let got = ndi.tools[0].rotation_wxyz[0];
    let rounded = q.map(|v| (v * 1e6).round() / 1e6);
    let n = rounded.iter().map(|v| v * v).sum::<f64>().sqrt();
    for a in 0..4 {
        assert!(
            (got[a] - rounded[a] / n).abs() < 1e-12,
            "NDI {got:?} against PLUS {q:?}"
        );
    }
    assert!(got[0] >= 0.0 && q[0] >= 0.0);
}

#[test]
fn plus_tracker_buffers_read_like_their_headers() {
    check_plus(
        "plus/TestImages/Prostate10_tracker.igs.mha",
        &[("ToolToTracker", 10)],
    );
    check_plus(
        "plus/TestImages/SyntheticTrackerBuffer20.igs.mha",
        &[("ToolToTracker", 20)],
    );
    check_plus(
        "plus/TestImages/TimestampFilteringTest.igs.mha",
        &[("IdentityToIdentity", 500)],
    );
    check_plus(
        "plus/ConfigFiles/SlidingProbeTrackingData.igs.mha",
        &[
            ("NeedleToTracker", 85),
            ("ProbeToTracker", 85),
            ("ReferenceToTracker", 85),
        ],
    );
    check_plus(
        "plus/TestImages/ReferenceToRASCalibration.igs.mha",
        &[("ReferenceToTracker", 93), ("StylusToTracker", 93)],
    );
}

#[test]
fn plus_video_sequences_read_their_tracking_header_only() {
    check_plus(
        "plus/TestImages/UsSimulatorOutputSpinePhantom2CurvilinearBaselineNoUS.igs.mha",
        &[
            ("ProbeToTracker", 15),
            ("ReferenceToTracker", 15),
            ("StylusToTracker", 15),
        ],
    );
    check_plus(
        "plus/TestImages/Prostate10_video.igs.mhd",
        &[("ToolToTracker", 9)],
    );
    check_plus(
        "plus/TestImages/BkCurvilinearRfData.igs.mhd",
        &[("ReferenceToTracker", 1), ("StylusToTracker", 1)],
    );
}

/// A PLUS header with transforms but no `Seq_Frame<N>_Timestamp` at all (an old PLUS test
/// file): refused, naming the transform and the missing key — no time is invented.
#[test]
fn a_plus_sequence_without_timestamps_is_refused() {
    let rel = "plus/TestImages/MetaImageSequenceIOTest1.igs.mhd";
    let path = data(rel);
    let want = python_json("read_real_streams.py", &["plus".as_ref(), path.as_os_str()]);
    let custom = &want["tools"]["Custom"];
    assert_eq!(custom["frame"].as_array().unwrap().len(), 567);
    assert!(
        custom["timestamp"]
            .as_array()
            .unwrap()
            .iter()
            .all(Value::is_null),
        "the file really has no timestamps"
    );
    let e = PlusSequenceReader::default()
        .read(&path)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("MetaImageSequenceIOTest1.igs.mhd")
            && e.contains("Custom")
            && e.contains("no Seq_Frame0000_Timestamp"),
        "{e}"
    );
}

/// PLUS NRRD image sequences whose header holds no transform: refused as such.
#[test]
fn plus_nrrd_images_without_transforms_are_refused() {
    for rel in [
        "plus/TestImages/NrrdSample.igs.nrrd",
        "plus/TestImages/ColorNrrdSample.igs.nrrd",
    ] {
        let path = data(rel);
        let want = python_json("read_real_streams.py", &["plus".as_ref(), path.as_os_str()]);
        assert_eq!(want["tools"].as_object().unwrap().len(), 0, "{rel}");
        assert!(want["frames"].as_u64().unwrap() > 0, "{rel}: a sequence");
        let e = PlusSequenceReader::default()
            .read(&path)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(rel.rsplit('/').next().unwrap())
                && e.contains("no `Seq_Frame<N>_<A>To<B>Transform` keys"),
            "{rel}: {e}"
        );
    }
}

// ---------------------------------------------------------------------------------------
// UR RTDE recorder CSVs
// ---------------------------------------------------------------------------------------

/// Reads `rel` with the UR RTDE preset and checks every row against Python's `csv` +
/// `float`: stamps (exact decimal → ns), q, q̇, τ (`target_moment`) bit for bit, TCP position
/// (m → mm) and orientation (the rotation vector's matrix), digital outputs.
fn check_rtde(rel: &str, rows: usize) {
    let path = data(rel);
    let got = RtdeCsvReader::ur_rtde()
        .read(&path)
        .unwrap_or_else(|e| panic!("{rel}: {e}"));
    let want = python_json("read_real_streams.py", &["rtde".as_ref(), path.as_os_str()]);
    assert_eq!(got.len(), rows, "{rel}: samples");
    assert_eq!(want["rows"].as_u64().unwrap() as usize, rows, "{rel}");
    assert_eq!(got.joints(), 6);
    let stamps: Vec<i64> = want["timestamp"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| seconds_text_to_ns(s.as_str().unwrap()))
        .collect();
    assert_eq!(got.t_dev_ns.to_vec(), stamps, "{rel}: timestamps");
    let flat =
        |k: &str| -> Vec<f64> { want[k].as_array().unwrap().iter().flat_map(f64s).collect() };
    assert_eq!(got.q_rad.to_vec(), flat("q"), "{rel}: actual_q");
    assert_eq!(got.qd_rad_s.to_vec(), flat("qd"), "{rel}: actual_qd");
    assert_eq!(got.tau_nm.to_vec(), flat("tau"), "{rel}: target_moment");
    let dout: Vec<u32> = want["digital_out"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    assert_eq!(got.digital_out.to_vec(), dout, "{rel}: digital outputs");
    let mut worst_mm = 0.0f64;
    let mut worst_rot = 0.0f64;
    for (k, row) in want["tcp"].as_array().unwrap().iter().enumerate() {
        let p = f64s(row);
        for (g, w) in got.tcp_translation_mm[k].iter().zip(&p[..3]) {
            worst_mm = worst_mm.max((g - w * 1000.0).abs());
        }
        let want_r = nalgebra::Rotation3::new(nalgebra::Vector3::new(p[3], p[4], p[5]));
        let [w, x, y, z] = got.tcp_rotation_wxyz[k];
        let got_r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
            .to_rotation_matrix();
        worst_rot = worst_rot.max((got_r.matrix() - want_r.matrix()).abs().max());
    }
    eprintln!("{rel}: {rows} rows; TCP worst |Δp| {worst_mm:.1e} mm, |ΔR| {worst_rot:.1e}");
    assert!(worst_mm < 1e-9, "{rel}: TCP position off by {worst_mm} mm");
    assert!(worst_rot < 1e-12, "{rel}: TCP rotation off by {worst_rot}");
}

#[test]
fn rtde_recorder_csvs_read_like_python_csv() {
    check_rtde("rtde/nour427-TSSP-2024/examples/robot_data.csv", 10);
    // Stamps written from Python floats (`4029.5389999999998`): more than 9 decimals, read
    // to the nearest ns.
    check_rtde(
        "rtde/ZhizhuoUp-RTDE_Python_Client_Library_Zhizhuo/examples/robot_data.csv",
        256,
    );
}

/// A recorder CSV of the TCP pose only (no joint positions): refused, naming the column.
#[test]
fn an_rtde_csv_without_joint_positions_is_refused() {
    let rel = "rtde/GiovanniGr-RTDE_Python_Client_Library/examples/robot_data.csv";
    let path = data(rel);
    let want = python_json("read_real_streams.py", &["rtde".as_ref(), path.as_os_str()]);
    assert!(want["q"].is_null() && !want["tcp"].is_null());
    let e = RtdeCsvReader::ur_rtde()
        .read(&path)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("robot_data.csv:1") && e.contains("missing required column `actual_q_0`"),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------------
// NDI
// ---------------------------------------------------------------------------------------

/// A CSV written by a program on the NDI Combined API (not an NDI Track export): refused at
/// its first line.
#[test]
fn an_ndi_api_csv_that_is_not_a_track_export_is_refused() {
    let rel = "ndi/Andrew-Raz-ACRV-ndi_tracker_project/NDIdata_snakeravenTest_2_2_21.csv";
    let e = NdiCsvReader::default()
        .read(&data(rel))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("NDIdata_snakeravenTest_2_2_21.csv:1")
            && e.contains("not an NDI Track header")
            && e.contains("`Tools`"),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------------
// MCAP
// ---------------------------------------------------------------------------------------

/// rosbag2's own test bags hold no robot state: each is refused naming the missing
/// joint-state topic and listing the file's topics with their schemas — every topic that has
/// messages (by mcap-python) is listed, and nothing that is not in the file.
#[test]
fn rosbag2_test_bags_without_joint_states_are_refused_with_their_topics() {
    let bags = [
        "mcap/rosbag2/rosbag2_py/test/resources/mcap/talker/talker.mcap",
        "mcap/rosbag2/rosbag2_tests/resources/mcap/cdr_test/cdr_test_0.mcap",
        "mcap/rosbag2/rosbag2_cpp/test/rosbag2_cpp/bags/only_topics.mcap",
        "mcap/rosbag2/rosbag2_transport/test/resources/mcap/test_bag_for_seek/test_bag_for_seek_0.mcap",
        "mcap/rosbag2/rosbag2_tests/resources/mcap/bag_with_topics_and_service_events/bag_with_topics_and_service_events.mcap",
    ];
    for rel in bags {
        let path = data(rel);
        let want = python_json("read_real_streams.py", &["mcap".as_ref(), path.as_os_str()]);
        let topics = want["topics"].as_object().unwrap();
        assert!(!topics.contains_key("/joint_states"), "{rel}");
        let e = McapRobotReader::new(McapTopics {
            joint_states: "/joint_states".into(),
            tcp_pose: "/tcp_pose".into(),
            tcp_frame: None,
        })
        .read(&path)
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(rel.rsplit('/').next().unwrap())
                && e.contains("topic /joint_states")
                && e.contains("not in the file"),
            "{rel}: {e}"
        );
        let listing = e.split("the file has: ").nth(1).unwrap_or("");
        for (topic, t) in topics {
            if t["messages"].as_u64().unwrap() > 0 {
                let schema = t["schema"].as_str().unwrap();
                assert!(
                    listing.contains(&format!("{topic} ({schema})")),
                    "{rel}: {topic} ({schema}) not listed: {e}"
                );
            }
        }
        for item in listing.split(", ") {
            let topic = item.split(" (").next().unwrap();
            assert!(topics.contains_key(topic), "{rel}: lists {topic:?}: {e}");
        }
    }
}

// ---------------------------------------------------------------------------------------
// DICOM: what the current reader does right
// ---------------------------------------------------------------------------------------

/// Voxels and geometry written by `real_dicom_values.py`.
struct Values {
    dims: [usize; 3],
    lps_from_index: Option<nalgebra::Matrix4<f64>>,
    voxels: Vec<f32>,
}

fn values(kind: &str, files: &[PathBuf]) -> Values {
    let tmp = tempdir();
    let out = tmp.path().join("v");
    let mut args: Vec<&std::ffi::OsStr> = vec![kind.as_ref(), out.as_os_str()];
    args.extend(files.iter().map(|f| f.as_os_str()));
    let (ok, text) = run_python("real_dicom_values.py", &args);
    assert!(ok, "{text}");
    let info: Value =
        serde_json::from_slice(&std::fs::read(out.with_extension("json")).unwrap()).unwrap();
    let bytes = std::fs::read(out.with_extension("f32")).unwrap();
    let voxels = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let d = f64s(&info["dims"]);
    let lps_from_index = info["lps_from_index"].as_array().map(|rows| {
        let r: Vec<Vec<f64>> = rows.iter().map(f64s).collect();
        nalgebra::Matrix4::from_fn(|i, j| r[i][j])
    });
    Values {
        dims: [d[0] as usize, d[1] as usize, d[2] as usize],
        lps_from_index,
        voxels,
    }
}

fn dicom_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    v.sort();
    v
}

/// The volume equals pydicom's modality-LUT values voxel for voxel, and its affine
/// pydicom's IOP/IPP/PixelSpacing affine within 1e-6 mm.
fn assert_same_as_pydicom(what: &str, vol: &Volume, want: &Values) {
    assert_eq!(vol.dims(), want.dims, "{what}: dims");
    let differing = vol
        .voxels
        .iter()
        .zip(&want.voxels)
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(differing, 0, "{what}: voxels differ from pydicom's");
    let d = (vol.lps_from_index() - want.lps_from_index.unwrap())
        .abs()
        .max();
    assert!(d < 1e-6, "{what}: affine off by {d} mm");
    eprintln!(
        "{what}: {:?} voxels = pydicom's, affine Δ {d:.1e} mm",
        vol.dims()
    );
}

/// pydicom's MR_small in six transfer syntaxes (explicit/implicit little endian, big endian
/// twice, RLE, JPEG 2000 lossless): each reads to the uncompressed file's values, as pydicom
/// reads them.
#[test]
fn pydicom_mr_small_reads_the_same_in_every_transfer_syntax_it_decodes() {
    let dir = data("dicom/pydicom_mr_small");
    let want = values("dicom", &[dir.join("MR_small.dcm")]);
    for name in [
        "MR_small.dcm",
        "MR_small_implicit.dcm",
        "MR_small_bigendian.dcm",
        "MR_small_expb.dcm",
        "MR_small_RLE.dcm",
        "MR_small_jp2klossless.dcm",
    ] {
        let tmp = tempdir();
        std::fs::copy(dir.join(name), tmp.path().join(name)).unwrap();
        let vol = read_dicom_series(tmp.path(), &DicomSeriesReader::default())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_same_as_pydicom(name, &vol, &want);
    }
}

/// Two reconstructions of one Philips CT scan (dcm_qa_ct S21570: STD BRAIN 1 mm and BONE
/// BRAIN 1 mm, six slices each), each read from its own folder, and pydicom's CT_small.
#[test]
fn real_ct_series_read_as_pydicom_reads_them() {
    for rel in [
        "dicom/dcm_qa_ct_philips_S21570/S2020",
        "dicom/dcm_qa_ct_philips_S21570/S2030",
        "dicom/pydicom_ct_small",
    ] {
        let dir = data(rel);
        let want = values("dicom", &dicom_files(&dir));
        let vol = read_dicom_series(&dir, &DicomSeriesReader::default())
            .unwrap_or_else(|e| panic!("{rel}: {e}"));
        assert_same_as_pydicom(rel, &vol, &want);
    }
}

/// dcm2niix's transfer-syntax set (dcm_qa_ts: one Siemens MOSAIC image stored nine ways):
/// every file unpacks to the 64×64×35 volume that equals dcm2niix's reference voxel for voxel,
/// with its affine within 1e-4 mm (finding 4: the MOSAIC is unpacked, not read as one
/// 384×384 plane): explicit/implicit little endian, big endian, deflate, JPEG lossless by two
/// encoders, JPEG-LS lossless and near-lossless (finding 5, with the `jpeg-ls` feature) and
/// JPEG 2000.
#[test]
fn dcm_qa_ts_transfer_syntaxes_match_the_dcm2niix_reference() {
    let root = data("dicom/dcm_qa_ts");
    let reference = values("nifti", &[root.join("Ref/1.nii")]);
    assert_eq!(reference.dims, [64, 64, 35]);
    let want_affine = reference.lps_from_index.unwrap();
    let mut files = vec![
        ("1.dcm", "1.2.840.10008.1.2.1"),
        ("2.dcm", "1.2.840.10008.1.2"),
        ("3.dcm", "1.2.840.10008.1.2.2"),
        ("4.dcm", "1.2.840.10008.1.2.5"),
        ("5.dcm", "1.2.840.10008.1.2.4.70"),
        ("6.dcm", "1.2.840.10008.1.2.4.70"),
        ("9.dcm", "1.2.840.10008.1.2.4.90"),
    ];
    // Two JPEG-LS lossless encoders (near-lossless is CT1_JLSN's, below).
    let jpeg_ls = [
        ("7.dcm", "1.2.840.10008.1.2.4.80"),
        ("8.dcm", "1.2.840.10008.1.2.4.80"),
    ];
    if cfg!(feature = "jpeg-ls") {
        files.extend(jpeg_ls);
    }
    for (file, ts) in files {
        let tmp = tempdir();
        std::fs::copy(root.join("In").join(file), tmp.path().join(file)).unwrap();
        let vol = read_dicom_series(tmp.path(), &DicomSeriesReader::default())
            .unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(
            vol.provenance.transfer_syntax.as_deref(),
            Some(ts),
            "{file}"
        );
        assert_eq!(vol.dims(), [64, 64, 35], "{file}: the MOSAIC unpacks");
        let differing = vol
            .voxels
            .iter()
            .zip(&reference.voxels)
            .filter(|(a, b)| a != b)
            .count();
        let d = (vol.lps_from_index() - want_affine).abs().max();
        assert_eq!(differing, 0, "{file}: voxels differ from dcm2niix's");
        assert!(d < 1e-4, "{file}: affine off by {d} mm");
        eprintln!("{file} ({ts}): = dcm2niix reference, affine Δ {d:.1e} mm");
    }
    if !cfg!(feature = "jpeg-ls") {
        for (file, ts) in jpeg_ls {
            let tmp = tempdir();
            std::fs::copy(root.join("In").join(file), tmp.path().join(file)).unwrap();
            let e = read_dicom_series(tmp.path(), &DicomSeriesReader::default())
                .unwrap_err()
                .to_string();
            assert!(e.contains(ts) && e.contains("--features jpeg-ls"), "{e}");
        }
    }
}

// ---------------------------------------------------------------------------------------
// DICOM: issue 19's findings on real files
// ---------------------------------------------------------------------------------------

fn series_uid_of(file: &Path) -> String {
    let tmp = tempdir();
    std::fs::copy(file, tmp.path().join("x.dcm")).unwrap();
    read_dicom_series(tmp.path(), &DicomSeriesReader::default())
        .unwrap()
        .provenance
        .series_uid
        .unwrap()
}

/// Findings 1 and 2: a Philips CT study as exported (dcm_qa_ct S21570) holds a localizer, four
/// Secondary Captures (survey images and an RGB dose report without geometry) and three
/// DICOMDIR-like directory files beside two reconstructions of one scan. The two
/// reconstructions tie (same size, six slices): refused with both listed and the settings to
/// choose with. Named, each reads as pydicom reads it, and every other object is skipped,
/// counted and listed with its reason.
#[test]
fn a_pacs_study_folder_skips_its_non_volume_objects_and_refuses_the_tie() {
    let dir = data("dicom/dcm_qa_ct_philips_S21570");
    let e = read_dicom_series(&dir, &DicomSeriesReader::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("2 stacks tie")
            && e.contains("series number 202")
            && e.contains("series number 203")
            && e.contains("ct_series_uid"),
        "{e}"
    );
    for sub in ["S2020", "S2030"] {
        let files = dicom_files(&dir.join(sub));
        let uid = series_uid_of(&files[0]);
        let vol = read_dicom_series(
            &dir,
            &DicomSeriesReader {
                series_uid: Some(uid),
                ..Default::default()
            },
        )
        .unwrap_or_else(|e| panic!("{sub}: {e}"));
        assert_same_as_pydicom(sub, &vol, &values("dicom", &files));
        let skipped: Vec<(String, String)> = vol
            .provenance
            .skipped
            .iter()
            .map(|s| (s.file.clone(), format!("{:?}", s.kind)))
            .collect();
        let want: Vec<(String, String)> = [
            ("DIRFILE", "Dicomdir"),
            ("S1000/DIRFILE", "Dicomdir"),
            ("S1000/I10", "Localizer"),
            ("S4010/DIRFILE", "Dicomdir"),
            ("S4010/I10", "NotCrossSectional"),
            ("S4010/I20", "NotCrossSectional"),
            ("S4010/I30", "NotCrossSectional"),
            ("S4010/I50", "NotCrossSectional"),
        ]
        .iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
        assert_eq!(skipped, want, "{sub}");
        let note = vol.provenance.warnings.join("\n");
        assert!(
            note.contains(
                "8 files skipped as no volume slice: 3 DICOMDIR, 4 not a CT, MR or PET image (secondary capture, ultrasound, X-ray, segmentation, …), 1 localizer [Secondary Capture Image Storage]"
            ),
            "{note}"
        );
        assert!(
            vol.summary()
                .to_string()
                .contains("skipped S4010/I50: not a CT, MR or PET image (secondary capture, ultrasound, X-ray, segmentation, …) (Secondary Capture Image Storage)")
        );
    }
}

/// The reference's values at `vol`'s voxels, by world position: `reference⁻¹ · vol` must be
/// a signed permutation with an integer shift (the same grid, perhaps flipped or reordered,
/// as dcm2niix reorders slices), checked within 1e-4 voxel.
fn reference_at_our_voxels(what: &str, vol: &Volume, reference: &Values) -> Vec<f32> {
    values_on_grid(
        what,
        vol.lps_from_index(),
        vol.dims(),
        &reference.lps_from_index.unwrap(),
        reference.dims,
        &reference.voxels,
    )
}

/// The Philips sidecar's slopes: `(RescaleSlope, MR private ScaleSlope)`.
fn philips_slopes(json: &Path) -> (f64, f64) {
    let j: Value = serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap();
    (
        j["PhilipsRescaleSlope"].as_f64().unwrap(),
        j["PhilipsScaleSlope"].as_f64().unwrap(),
    )
}

/// Finding 3: Philips' enhanced B0-map MR (dcm_qa_enh IM_0027_fMAP: 64 frames, a magnitude
/// and a field map at the same 32 positions) splits into two stacks by frame type and
/// dimension index. The rule reads the magnitude; stack 1 is the field map. Both match
/// dcm2niix's references: the field map in Hz within 0.01 Hz, the magnitude up to dcm2niix's
/// "precise float" factor 1/(RescaleSlope · ScaleSlope) from its own sidecar; each voxel is
/// compared with the reference's voxel at the same position (the grids agree within 1e-4
/// voxel).
#[test]
fn a_philips_enhanced_b0_map_splits_into_magnitude_and_field_map() {
    let root = data("dicom/dcm_qa_enh_philips_fmap");
    let dir = root.join("In/Philips");
    let magnitude = read_dicom_series(&dir, &DicomSeriesReader::default()).unwrap();
    assert_eq!(magnitude.dims(), [64, 64, 32]);
    let note = magnitude.provenance.warnings.join("\n");
    assert!(
        note.contains("stack 2 of 2") && note.contains("MAGNITUDE"),
        "{note}"
    );
    let e1 = values("nifti", &[root.join("Ref/Philips_WIP_B0_NS_801_e1.nii")]);
    let (rs, ss) = philips_slopes(&root.join("Ref/Philips_WIP_B0_NS_801_e1.json"));
    let factor = 1.0 / (rs * ss);
    let peak = e1.voxels.iter().copied().fold(0f32, f32::max) as f64;
    let e1_here = reference_at_our_voxels("magnitude", &magnitude, &e1);
    let worst = magnitude
        .voxels
        .iter()
        .zip(&e1_here)
        .map(|(&a, &b)| (f64::from(a) * factor - f64::from(b)).abs())
        .fold(0.0, f64::max);
    assert!(worst / peak < 1e-4, "magnitude off by {worst} of {peak}");
    let uid = magnitude.provenance.series_uid.clone();
    let map = read_dicom_series(
        &dir,
        &DicomSeriesReader {
            series_uid: uid,
            stack: Some(1),
            ..Default::default()
        },
    )
    .unwrap();
    let e2 = values(
        "nifti",
        &[root.join("Ref/Philips_WIP_B0_NS_801_e2_fieldmaphz.nii")],
    );
    let e2_here = reference_at_our_voxels("field map", &map, &e2);
    let worst = map
        .voxels
        .iter()
        .zip(&e2_here)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 0.01, "field map off by {worst} Hz");
    eprintln!(
        "fMAP: magnitude rel Δ {:.1e}, field map Δ {worst} Hz",
        worst / peak as f32
    );
}

/// Stack `stack` of the series `file` belongs to, read from `dir`.
fn read_stack(dir: &Path, file: &Path, stack: usize) -> Volume {
    read_dicom_series(
        dir,
        &DicomSeriesReader {
            series_uid: Some(series_uid_of(file)),
            stack: Some(stack),
            ..Default::default()
        },
    )
    .unwrap()
}

/// A 4-D dcm2niix reference's first volume (`real_dicom_values.py nifti4d`): its voxel sum and
/// its LPS affine in the crate's layout.
fn first_reference_volume(reference: &Path) -> (f64, nalgebra::Matrix4<f64>) {
    let (ok, text) = run_python(
        "real_dicom_values.py",
        &["nifti4d".as_ref(), reference.as_os_str()],
    );
    assert!(ok, "{text}");
    let want: Value = serde_json::from_str(text.trim()).unwrap();
    let lps: Vec<Vec<f64>> = want["lps_from_index"]
        .as_array()
        .unwrap()
        .iter()
        .map(f64s)
        .collect();
    (
        want["first_volume_sum"].as_f64().unwrap(),
        nalgebra::Matrix4::from_fn(|i, j| lps[i][j]),
    )
}

/// Finding 4: two MOSAIC time points of one series (dcm_qa axasc35) unpack to two 64×64×35
/// stacks that tie (refused, both listed); the first named equals the reference's first
/// volume.
#[test]
fn a_mosaic_time_series_unpacks_and_its_time_points_tie() {
    let root = data("dicom/dcm_qa_siemens_mosaic_axasc35");
    let dir = root.join("In");
    let e = read_dicom_series(&dir, &DicomSeriesReader::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("2 stacks tie")
            && e.contains("mosaic instance 1")
            && e.contains("mosaic instance 2"),
        "{e}"
    );
    let files = {
        let mut v = Vec::new();
        let mut stack = vec![dir.clone()];
        while let Some(d) = stack.pop() {
            for entry in std::fs::read_dir(&d).unwrap() {
                let p = entry.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.file_name().unwrap().to_string_lossy().starts_with("MR.") {
                    v.push(p);
                }
            }
        }
        v.sort();
        v
    };
    let first = read_stack(&dir, &files[0], 1);
    assert_eq!(first.dims(), [64, 64, 35]);
    let (sum, lps) = first_reference_volume(&root.join("Ref/ax_asc_35sl_6.nii"));
    assert_eq!(first.voxels.iter().map(|&v| f64::from(v)).sum::<f64>(), sum);
    let d = (first.lps_from_index() - lps).abs().max();
    assert!(d < 1e-4, "affine off by {d} mm");
}

/// Finding 5: JPEG-LS CT and MR. pydicom's MR_small as JPEG-LS lossless equals the
/// uncompressed file; pylibjpeg-data's CT1 as JPEG-LS near-lossless equals pydicom's decode
/// of the same file (pyjpegls, CharLS's Python binding).
#[test]
fn jpeg_ls_ct_and_mr_decode_as_pydicom_decodes_them() {
    let lossless = data("dicom/pydicom_mr_small/MR_small_jpeg_ls_lossless.dcm");
    let near = data("dicom/jpeg_ls/pylibjpeg-data/CT1_JLSN.dcm");
    for (file, reference) in [
        (
            lossless.clone(),
            data("dicom/pydicom_mr_small/MR_small.dcm"),
        ),
        (near.clone(), near.clone()),
    ] {
        let tmp = tempdir();
        std::fs::copy(&file, tmp.path().join("x.dcm")).unwrap();
        let got = read_dicom_series(tmp.path(), &DicomSeriesReader::default());
        if cfg!(feature = "jpeg-ls") {
            let vol = got.unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            assert_same_as_pydicom(
                &file.display().to_string(),
                &vol,
                &values("dicom", &[reference]),
            );
        } else {
            let e = got.unwrap_err().to_string();
            assert!(e.contains("--features jpeg-ls"), "{e}");
        }
    }
}

/// Elements stored with VR UN (pydicom-data's explicit_VR-UN.dcm, a JPEG 2000 CT whose
/// attributes are all UN) read as their dictionary VR: PixelSpacing 0.859375, not the ASCII
/// codes of its digits; the values equal pydicom's.
#[test]
fn un_elements_read_as_their_dictionary_vr() {
    let dir = data("dicom/pydicom_un");
    let vol = read_dicom_series(&dir, &DicomSeriesReader::default()).unwrap();
    assert_eq!(vol.geometry.spacing_mm()[0], 0.859375);
    assert_same_as_pydicom(
        "explicit_VR-UN",
        &vol,
        &values("dicom", &[dir.join("explicit_VR-UN.dcm")]),
    );
}

/// An enhanced MR without functional groups (pydicom-data's emri_small) cannot place its
/// frames: refused, naming the sequence, when it is the series read.
#[test]
fn frames_without_positions_are_refused_when_read() {
    let tmp = tempdir();
    std::fs::copy(
        data("dicom/jpeg_ls/pydicom-data/emri_small.dcm"),
        tmp.path().join("x.dcm"),
    )
    .unwrap();
    let e = read_dicom_series(tmp.path(), &DicomSeriesReader::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("(5200,9230)")
            && e.contains("10 frames but 0 per-frame functional group items")
            && e.contains("the folder holds no other volume (1 file skipped"),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------------
// Survey of uncommitted files
// ---------------------------------------------------------------------------------------

/// One outcome line: `read: …` or `refused: <message>`.
fn outcome(kind: &str, path: &Path) -> String {
    let topics = McapTopics {
        joint_states: "/joint_states".into(),
        tcp_pose: "/tcp_pose".into(),
        tcp_frame: None,
    };
    let r: Result<String, String> = match kind {
        "plus" => PlusSequenceReader::default()
            .read(path)
            .map(|l| {
                l.tools
                    .iter()
                    .map(|t| format!("{} ×{}", t.name, t.len()))
                    .collect::<Vec<_>>()
                    .join(", ")
            })
            .map_err(|e| e.to_string()),
        "ndi" => NdiCsvReader::default()
            .read(path)
            .map(|l| format!("{} tools", l.tools.len()))
            .map_err(|e| e.to_string()),
        "rtde" => RtdeCsvReader::ur_rtde()
            .read(path)
            .map(|s| {
                format!(
                    "{} samples, {} joints, tcp {}, tau {}",
                    s.len(),
                    s.joints(),
                    !s.tcp_translation_mm.is_empty(),
                    !s.tau_nm.is_empty()
                )
            })
            .map_err(|e| e.to_string()),
        "mcap" => McapRobotReader::new(topics)
            .read(path)
            .map(|s| format!("{} samples, {} joints", s.len(), s.joints()))
            .map_err(|e| e.to_string()),
        "dicom" => read_dicom_series(path, &DicomSeriesReader::default())
            .map(|v| format!("{:?} {:?}", v.dims(), v.modality))
            .map_err(|e| e.to_string()),
        other => Err(format!("unknown kind {other}")),
    };
    match r {
        Ok(s) => format!("read: {s}"),
        Err(e) => format!("refused: {e}"),
    }
}

/// `ARTHROCUT_REAL_FILES=list.txt cargo test --test real_files -- --ignored survey`: each
/// line of the list is `<plus|ndi|rtde|mcap|dicom> <path>`; prints `path\toutcome`.
#[test]
#[ignore]
fn survey_files_listed_in_env() {
    let list = std::env::var("ARTHROCUT_REAL_FILES").expect("ARTHROCUT_REAL_FILES=list file");
    for line in std::fs::read_to_string(list).unwrap().lines() {
        let Some((kind, path)) = line.trim().split_once(' ') else {
            continue;
        };
        println!("{path}\t{}", outcome(kind, Path::new(path.trim())));
    }
}

/// The DICOM outcomes SOURCES.md first observed with the CLI, asserted: Siemens XA10's
/// enhanced fMRI splits into its four time points, which tie ("4-D"), and the first named
/// has the reference's grid; a folder holding only a localizer, or only secondary captures,
/// holds no volume and says what it skipped; JPEG-LS secondary captures are skipped by SOP
/// class before any decoding.
#[test]
fn non_volume_folders_and_4d_series_are_refused_for_the_right_reason() {
    let xa10 = data("dicom/dcm_qa_enh_siemens_xa10/In");
    let e = read_dicom_series(&xa10, &DicomSeriesReader::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("4 stacks tie") && e.contains("4-D"), "{e}");
    let first = read_stack(
        &xa10,
        &data("dicom/dcm_qa_enh_siemens_xa10/In/Siemens/XA10/6_1.dcm"),
        1,
    );
    assert_eq!(first.dims(), [64, 64, 6]);
    let (sum, lps) = first_reference_volume(&data(
        "dicom/dcm_qa_enh_siemens_xa10/Ref/Siemens_REST1_w_SMS_PF7-8_6.nii",
    ));
    let m = lps.try_inverse().unwrap() * first.lps_from_index();
    let off = (m - m.map(f64::round)).abs().max();
    assert!(
        off < 1e-3,
        "XA10 stack 1 is not on the reference's grid: {m}"
    );
    assert_eq!(
        first.voxels.iter().map(|&v| f64::from(v)).sum::<f64>(),
        sum,
        "XA10 time point 1"
    );

    for (dir, want) in [
        (
            "dicom/dcm_qa_ct_philips_S21570/S1000",
            "no DICOM volume found (2 files skipped as no volume slice: 1 DICOMDIR, 1 localizer)",
        ),
        (
            "dicom/dcm_qa_ct_philips_S21570/S4010",
            "no DICOM volume found (5 files skipped as no volume slice: 1 DICOMDIR, 4 not a CT, MR or PET image",
        ),
        ("dicom/jpeg_ls/pydicom", "[Secondary Capture Image Storage]"),
    ] {
        let e = read_dicom_series(&data(dir), &DicomSeriesReader::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains(want), "{dir}: {e}");
    }
}
