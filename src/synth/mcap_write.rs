//! Writes the robot controller stream as a ROS 2 MCAP file, as `ros2 bag record -s mcap`
//! would: profile `ros2`, zstd chunks, `ros2msg` schemas holding the full concatenated
//! message definitions, and CDR (XCDR1, little-endian) payloads.
//!
//! The CDR is written by hand rather than through `cdr-encoding`: naming the byte order for
//! `cdr-encoding` needs the `byteorder` crate, which is not a dependency of this crate, and
//! the two message types need only five primitives. Alignment follows XCDR1 (the plain CDR
//! ROS 2 middlewares use): every primitive is aligned to its own size (float64 to 8),
//! measured from the start of the body, i.e. after the 4-byte encapsulation header.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use mcap::records::MessageHeader;

use crate::error::{Error, IoContext, Result};
use crate::geom::Pose;
use crate::time::NS_PER_S;

/// One robot controller sample as recorded to ROS 2.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotMsg {
    /// `header.stamp` in ns, device clock (may be seconds-since-boot scale); must be ≥ 0.
    pub stamp_ns: i64,
    /// Recorder receive time in ns (the MCAP log and publish time).
    pub log_time_ns: u64,
    /// Joint positions, rad.
    pub position_rad: [f64; 6],
    /// Joint velocities, rad/s.
    pub velocity_rad_s: [f64; 6],
    /// Joint torques, N·m.
    pub effort_nm: [f64; 6],
    /// TCP pose in the base frame, mm; written to the message in metres as ROS requires.
    pub base_from_tcp: Pose,
}

/// Topic, joint and frame names of the robot stream.
#[derive(Debug, Clone, PartialEq)]
pub struct McapTopicNames {
    /// Topic of the `sensor_msgs/msg/JointState` messages, e.g. `/joint_states`.
    pub joint_states: String,
    /// Topic of the `geometry_msgs/msg/PoseStamped` TCP messages, e.g. `/tcp_pose`.
    pub tcp_pose: String,
    /// `JointState.name`, base to wrist.
    pub joint_names: [String; 6],
    /// `header.frame_id` of both messages (the frame the TCP pose is expressed in).
    pub base_frame: String,
}

/// ROS 2 type name of the joint-state schema.
pub const JOINT_STATE_TYPE: &str = "sensor_msgs/msg/JointState";
/// ROS 2 type name of the TCP-pose schema.
pub const POSE_STAMPED_TYPE: &str = "geometry_msgs/msg/PoseStamped";

const JOINT_STATE_MSG: &str = "\
# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).
#
# Each joint is uniquely identified by its name
# The header specifies the time at which the joint states were recorded. All the joint states
# in one message have to be recorded at the same time.
#
# This message consists of a multiple arrays, one for each part of the joint state.
# The goal is to make each of the fields optional. When e.g. your joints have no
# effort associated with them, you can leave the effort array empty.
#
# All arrays in this message should have the same size, or be empty.
# This is the only way to uniquely associate the joint name with the correct
# states.

std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort
";

const HEADER_MSG: &str = "\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
";

const TIME_MSG: &str = "\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.
# e.g.
# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}
# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}
uint32 nanosec
";

const POSE_STAMPED_MSG: &str = "\
# A Pose with reference coordinate frame and timestamp

std_msgs/Header header
Pose pose
";

const POSE_MSG: &str = "\
# A representation of pose in free space, composed of position and orientation.

Point position
Quaternion orientation
";

const POINT_MSG: &str = "\
# This contains the position of a point in free space
float64 x
float64 y
float64 z
";

const QUATERNION_MSG: &str = "\
# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1
";

/// QoS that rosbag2 (Humble) records for a reliable, volatile publisher.
const OFFERED_QOS: &str = "\
- history: 3
  depth: 0
  reliability: 1
  durability: 2
  deadline:
    sec: 2147483647
    nsec: 4294967295
  lifespan:
    sec: 2147483647
    nsec: 4294967295
  liveliness: 1
  liveliness_lease_duration:
    sec: 2147483647
    nsec: 4294967295
  avoid_ros_namespace_conventions: false";

/// The complete `ros2msg` definition: the top-level text, then each dependency (depth
/// first, dependencies of one type in sorted order, as rosbag2's
/// `LocalMessageDefinitionSource` emits them) after `\n`, 80 `=`, and `MSG: pkg/Type`.
fn full_definition(top: &str, deps: &[(&str, &str)]) -> String {
    let mut s = String::from(top);
    for (name, text) in deps {
        s.push('\n');
        s.push_str(&"=".repeat(80));
        s.push_str("\nMSG: ");
        s.push_str(name);
        s.push('\n');
        s.push_str(text);
    }
    s
}

/// `sensor_msgs/msg/JointState` as rosbag2 stores it in an MCAP schema.
pub fn joint_state_definition() -> String {
    full_definition(
        JOINT_STATE_MSG,
        &[
            ("std_msgs/Header", HEADER_MSG),
            ("builtin_interfaces/Time", TIME_MSG),
        ],
    )
}

/// `geometry_msgs/msg/PoseStamped` as rosbag2 stores it in an MCAP schema.
pub fn pose_stamped_definition() -> String {
    full_definition(
        POSE_STAMPED_MSG,
        &[
            ("geometry_msgs/Pose", POSE_MSG),
            ("geometry_msgs/Point", POINT_MSG),
            ("geometry_msgs/Quaternion", QUATERNION_MSG),
            ("std_msgs/Header", HEADER_MSG),
            ("builtin_interfaces/Time", TIME_MSG),
        ],
    )
}

/// A CDR little-endian message buffer; alignment is relative to the body (after the
/// 4-byte encapsulation header).
struct Cdr {
    buf: Vec<u8>,
}

impl Cdr {
    const HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

    fn begin(&mut self) {
        self.buf.clear();
        self.buf.extend_from_slice(&Self::HEADER);
    }

    fn align(&mut self, n: usize) {
        let body = self.buf.len() - Self::HEADER.len();
        let pad = (n - body % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// Length counts the NUL terminator; callers have checked the text holds no NUL.
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    fn f64_seq(&mut self, v: &[f64]) {
        self.u32(v.len() as u32);
        for &x in v {
            self.f64(x);
        }
    }

    /// `std_msgs/Header`.
    fn header(&mut self, sec: i32, nanosec: u32, frame_id: &str) {
        self.i32(sec);
        self.u32(nanosec);
        self.string(frame_id);
    }
}

fn joint_state_cdr(cdr: &mut Cdr, sec: i32, nanosec: u32, topics: &McapTopicNames, s: &RobotMsg) {
    cdr.begin();
    cdr.header(sec, nanosec, &topics.base_frame);
    cdr.u32(topics.joint_names.len() as u32);
    for name in &topics.joint_names {
        cdr.string(name);
    }
    cdr.f64_seq(&s.position_rad);
    cdr.f64_seq(&s.velocity_rad_s);
    cdr.f64_seq(&s.effort_nm);
}

fn pose_stamped_cdr(cdr: &mut Cdr, sec: i32, nanosec: u32, frame: &str, s: &RobotMsg) {
    cdr.begin();
    cdr.header(sec, nanosec, frame);
    let t = s.base_from_tcp.translation.vector / 1000.0;
    let q = s.base_from_tcp.rotation.coords; // x, y, z, w
    for v in [t.x, t.y, t.z, q[0], q[1], q[2], q[3]] {
        cdr.f64(v);
    }
}

/// `header.stamp` of a device time in ns: whole seconds and the nanosecond remainder.
fn ros_time(stamp_ns: i64) -> Option<(i32, u32)> {
    if stamp_ns < 0 {
        return None;
    }
    let sec = i32::try_from(stamp_ns / NS_PER_S).ok()?;
    Some((sec, (stamp_ns % NS_PER_S) as u32))
}

fn check_name(path: &Path, what: &str, name: &str) -> Result<()> {
    if name.contains('\0') {
        return Err(Error::invalid(
            path,
            format!("{what} {name:?} contains a NUL byte"),
        ));
    }
    Ok(())
}

/// Writes a ROS 2 MCAP (profile "ros2", zstd chunks) with sensor_msgs/msg/JointState on
/// joint_states and geometry_msgs/msg/PoseStamped on tcp_pose, one message each per sample.
///
/// Messages go out in slice order (JointState, then PoseStamped, per sample) with
/// `log_time = publish_time = log_time_ns` and per-channel sequence numbers from 1. The
/// output is byte-deterministic: single-threaded zstd, fixed channel metadata. All samples
/// are checked before the file is created, so a bad sample leaves no file behind.
pub fn write_robot_mcap(path: &Path, topics: &McapTopicNames, samples: &[RobotMsg]) -> Result<()> {
    for (what, topic) in [
        ("joint-state topic", &topics.joint_states),
        ("TCP topic", &topics.tcp_pose),
    ] {
        if topic.is_empty() {
            return Err(Error::invalid(path, format!("{what} name is empty")));
        }
    }
    if topics.joint_states == topics.tcp_pose {
        return Err(Error::invalid(
            path,
            format!(
                "joint states and TCP pose share the topic {:?}",
                topics.joint_states
            ),
        ));
    }
    check_name(path, "frame id", &topics.base_frame)?;
    for name in &topics.joint_names {
        check_name(path, "joint name", name)?;
    }
    let mut stamps = Vec::with_capacity(samples.len());
    for (i, s) in samples.iter().enumerate() {
        let stamp = ros_time(s.stamp_ns).ok_or_else(|| {
            Error::at_record(
                path,
                format!("sample {i} (topic {})", topics.joint_states),
                format!("header stamp {} ns is not in [0, 2^31) s", s.stamp_ns),
            )
        })?;
        stamps.push(stamp);
    }

    let file = File::create(path).at(path)?;
    let options = mcap::WriteOptions::new()
        .profile("ros2")
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0);
    let mcap_err = |topic: &str, e: mcap::McapError| match e {
        mcap::McapError::Io(io) => Error::io(path, io),
        other => Error::at_record(path, format!("topic {topic}"), other.to_string()),
    };
    let mut w = options
        .create(BufWriter::new(file))
        .map_err(|e| mcap_err("(header)", e))?;

    let metadata = BTreeMap::from([("offered_qos_profiles".to_string(), OFFERED_QOS.to_string())]);
    let js_schema = w
        .add_schema(
            JOINT_STATE_TYPE,
            "ros2msg",
            joint_state_definition().as_bytes(),
        )
        .map_err(|e| mcap_err(&topics.joint_states, e))?;
    let js_channel = w
        .add_channel(js_schema, &topics.joint_states, "cdr", &metadata)
        .map_err(|e| mcap_err(&topics.joint_states, e))?;
    let ps_schema = w
        .add_schema(
            POSE_STAMPED_TYPE,
            "ros2msg",
            pose_stamped_definition().as_bytes(),
        )
        .map_err(|e| mcap_err(&topics.tcp_pose, e))?;
    let ps_channel = w
        .add_channel(ps_schema, &topics.tcp_pose, "cdr", &metadata)
        .map_err(|e| mcap_err(&topics.tcp_pose, e))?;

    let mut cdr = Cdr {
        buf: Vec::with_capacity(512),
    };
    for (i, (s, &(sec, nanosec))) in samples.iter().zip(&stamps).enumerate() {
        let sequence = i as u32 + 1;
        let header = |channel_id| MessageHeader {
            channel_id,
            sequence,
            log_time: s.log_time_ns,
            publish_time: s.log_time_ns,
        };
        joint_state_cdr(&mut cdr, sec, nanosec, topics, s);
        w.write_to_known_channel(&header(js_channel), &cdr.buf)
            .map_err(|e| mcap_err(&topics.joint_states, e))?;
        pose_stamped_cdr(&mut cdr, sec, nanosec, &topics.base_frame, s);
        w.write_to_known_channel(&header(ps_channel), &cdr.buf)
            .map_err(|e| mcap_err(&topics.tcp_pose, e))?;
    }
    w.finish().map_err(|e| mcap_err("(summary)", e))?;
    w.into_inner()
        .into_inner()
        .map_err(|e| Error::io(path, e.into_error()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

    /// A tiny CDR reader mirroring the rules independently of [`Cdr`].
    struct Rd<'a> {
        b: &'a [u8],
        pos: usize,
    }

    impl<'a> Rd<'a> {
        fn new(b: &'a [u8]) -> Self {
            assert_eq!(&b[..4], &[0, 1, 0, 0], "encapsulation header");
            Rd { b, pos: 4 }
        }
        fn take(&mut self, n: usize) -> &'a [u8] {
            // Alignment relative to the body start (offset 4).
            while !(self.pos - 4).is_multiple_of(n) {
                assert_eq!(self.b[self.pos], 0, "padding must be zero");
                self.pos += 1;
            }
            let s = &self.b[self.pos..self.pos + n];
            self.pos += n;
            s
        }
        fn u32(&mut self) -> u32 {
            u32::from_le_bytes(self.take(4).try_into().unwrap())
        }
        fn i32(&mut self) -> i32 {
            i32::from_le_bytes(self.take(4).try_into().unwrap())
        }
        fn f64(&mut self) -> f64 {
            f64::from_le_bytes(self.take(8).try_into().unwrap())
        }
        fn string(&mut self) -> String {
            let n = self.u32() as usize;
            let bytes = &self.b[self.pos..self.pos + n];
            self.pos += n;
            assert_eq!(bytes.last(), Some(&0), "NUL terminator");
            String::from_utf8(bytes[..n - 1].to_vec()).unwrap()
        }
        fn f64_seq(&mut self) -> Vec<f64> {
            let n = self.u32() as usize;
            (0..n).map(|_| self.f64()).collect()
        }
        fn done(&self) {
            assert_eq!(self.pos, self.b.len(), "trailing bytes");
        }
    }

    fn topics() -> McapTopicNames {
        McapTopicNames {
            joint_states: "/joint_states".into(),
            tcp_pose: "/tcp_pose".into(),
            joint_names: [
                "shoulder_pan_joint",
                "shoulder_lift_joint",
                "elbow_joint",
                "wrist_1_joint",
                "wrist_2_joint",
                "wrist_3_joint",
            ]
            .map(String::from),
            base_frame: "base".into(),
        }
    }

    fn samples(n: usize) -> Vec<RobotMsg> {
        (0..n)
            .map(|i| {
                let f = i as f64;
                RobotMsg {
                    stamp_ns: 51_234_567_890_123 + i as i64 * 2_000_000,
                    log_time_ns: 1_772_442_840_000_000_000 + i as u64 * 2_000_117,
                    position_rad: std::array::from_fn(|j| 0.1 * j as f64 + 1e-3 * f),
                    velocity_rad_s: std::array::from_fn(|j| -0.01 * j as f64 + 1e-4 * f),
                    effort_nm: std::array::from_fn(|j| 3.0 + j as f64 + 0.5 * f),
                    base_from_tcp: Isometry3::from_parts(
                        Translation3::new(-400.0 + f, -150.5, 320.25),
                        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.01 * f),
                    ),
                }
            })
            .collect()
    }

    fn temp_path(tag: &str) -> std::path::PathBuf {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        std::env::temp_dir().join(format!(
            "arthrocut-mcap-{tag}-{}-{nanos}.mcap",
            std::process::id()
        ))
    }

    #[test]
    fn writes_readable_ros2_mcap() {
        let path = temp_path("read");
        let names = topics();
        let input = samples(50);
        write_robot_mcap(&path, &names, &input).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();

        // Header profile and zstd chunks.
        let mut profile = None;
        let mut compressions = Vec::new();
        for rec in mcap::read::LinearReader::new(&bytes).unwrap() {
            match rec.unwrap() {
                mcap::records::Record::Header(h) => profile = Some(h.profile),
                mcap::records::Record::Chunk { header, .. } => {
                    compressions.push(header.compression)
                }
                _ => {}
            }
        }
        assert_eq!(profile.as_deref(), Some("ros2"));
        assert!(!compressions.is_empty() && compressions.iter().all(|c| c == "zstd"));

        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let stats = summary.stats.as_ref().unwrap();
        assert_eq!(stats.message_count, 100);
        assert_eq!(
            stats
                .channel_message_counts
                .values()
                .copied()
                .collect::<Vec<_>>(),
            [50, 50]
        );
        // rosbags skips channel id 0 (it tests the id for truthiness).
        assert!(summary.channels.keys().all(|&id| id != 0));

        let mut js = Vec::new();
        let mut ps = Vec::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let schema = m.channel.schema.as_ref().unwrap();
            assert_eq!(schema.encoding, "ros2msg");
            assert_eq!(m.channel.message_encoding, "cdr");
            let text = std::str::from_utf8(&schema.data).unwrap();
            match m.channel.topic.as_str() {
                "/joint_states" => {
                    assert_eq!(schema.name, "sensor_msgs/msg/JointState");
                    assert!(
                        text.contains(&format!("\n{}\nMSG: std_msgs/Header\n", "=".repeat(80)))
                    );
                    assert!(text.contains("\nMSG: builtin_interfaces/Time\n"));
                    js.push(m);
                }
                "/tcp_pose" => {
                    assert_eq!(schema.name, "geometry_msgs/msg/PoseStamped");
                    for dep in [
                        "geometry_msgs/Pose",
                        "geometry_msgs/Point",
                        "geometry_msgs/Quaternion",
                    ] {
                        assert!(text.contains(&format!("\nMSG: {dep}\n")), "{dep}");
                    }
                    ps.push(m);
                }
                other => panic!("unexpected topic {other}"),
            }
        }
        assert_eq!((js.len(), ps.len()), (50, 50));

        for (i, (j, p)) in js.iter().zip(&ps).enumerate() {
            let s = &input[i];
            assert_eq!((j.log_time, j.publish_time), (s.log_time_ns, s.log_time_ns));
            assert_eq!(
                (p.log_time, p.sequence, j.sequence),
                (s.log_time_ns, i as u32 + 1, i as u32 + 1)
            );
            let (sec, nsec) = (
                (s.stamp_ns / NS_PER_S) as i32,
                (s.stamp_ns % NS_PER_S) as u32,
            );

            let mut r = Rd::new(&j.data);
            assert_eq!((r.i32(), r.u32()), (sec, nsec));
            assert_eq!(r.string(), "base");
            let n = r.u32();
            let got: Vec<String> = (0..n).map(|_| r.string()).collect();
            assert_eq!(got, names.joint_names.to_vec());
            assert_eq!(r.f64_seq(), s.position_rad.to_vec());
            assert_eq!(r.f64_seq(), s.velocity_rad_s.to_vec());
            assert_eq!(r.f64_seq(), s.effort_nm.to_vec());
            r.done();

            let mut r = Rd::new(&p.data);
            assert_eq!((r.i32(), r.u32()), (sec, nsec));
            assert_eq!(r.string(), "base");
            let t = s.base_from_tcp.translation.vector;
            let pos = [r.f64(), r.f64(), r.f64()];
            for k in 0..3 {
                assert!((pos[k] - t[k] / 1000.0).abs() < 1e-15, "metres");
            }
            let q = s.base_from_tcp.rotation;
            assert_eq!([r.f64(), r.f64(), r.f64(), r.f64()], [q.i, q.j, q.k, q.w]);
            r.done();
        }

        // Spot-check the byte layout of the first pose: "base\0" ends at body offset 17,
        // so Point.x is padded to body offset 24 (file offset 28).
        let p0 = &ps[0].data;
        assert_eq!(&p0[12..21], &[5, 0, 0, 0, b'b', b'a', b's', b'e', 0]);
        assert_eq!(&p0[21..28], &[0; 7]);
        assert_eq!(p0.len(), 4 + 24 + 7 * 8);
        assert!((f64::from_le_bytes(p0[28..36].try_into().unwrap()) + 0.4).abs() < 1e-15);
    }

    #[test]
    fn output_is_byte_deterministic() {
        let (a, b) = (temp_path("det-a"), temp_path("det-b"));
        let input = samples(50);
        write_robot_mcap(&a, &topics(), &input).unwrap();
        write_robot_mcap(&b, &topics(), &input).unwrap();
        let (ba, bb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        std::fs::remove_file(&a).unwrap();
        std::fs::remove_file(&b).unwrap();
        assert_eq!(ba, bb);
    }

    #[test]
    fn refuses_bad_stamps_and_reports_io_errors() {
        let path = temp_path("bad");
        let mut input = samples(3);
        input[2].stamp_ns = -1;
        let err = write_robot_mcap(&path, &topics(), &input)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("sample 2") && err.contains("/joint_states"),
            "{err}"
        );
        assert!(!path.exists());

        let missing = std::env::temp_dir()
            .join("arthrocut-no-such-dir")
            .join("x.mcap");
        let err = write_robot_mcap(&missing, &topics(), &samples(1)).unwrap_err();
        assert!(
            matches!(err, Error::Io { .. }) && err.to_string().contains("x.mcap"),
            "{err}"
        );
    }

    #[test]
    fn definitions_follow_rosbag2_layout() {
        let d = pose_stamped_definition();
        assert!(d.starts_with(POSE_STAMPED_MSG));
        let sep = format!("\n{}\n", "=".repeat(80));
        let parts: Vec<&str> = d.split(sep.as_str()).collect();
        let heads: Vec<&str> = parts[1..]
            .iter()
            .map(|p| p.lines().next().unwrap())
            .collect();
        assert_eq!(
            heads,
            [
                "MSG: geometry_msgs/Pose",
                "MSG: geometry_msgs/Point",
                "MSG: geometry_msgs/Quaternion",
                "MSG: std_msgs/Header",
                "MSG: builtin_interfaces/Time"
            ]
        );
        assert!(joint_state_definition().ends_with("uint32 nanosec\n"));
    }
}
