//! ROS 2 (and Foxglove JSON or protobuf) MCAP recordings of the robot → [`RobotStream`].
//!
//! Channels are selected by the topics of `case.toml [mcap]` ([`McapTopics`]) and decoded by
//! their schema name and message encoding:
//!
//! | Topic | Schema | Message encoding |
//! |---|---|---|
//! | `joint_states` | `sensor_msgs/msg/JointState` | `cdr` |
//! | `tcp_pose` | `geometry_msgs/msg/PoseStamped`, `geometry_msgs/msg/TransformStamped`, `tf2_msgs/msg/TFMessage` | `cdr` |
//! | `tcp_pose` | `foxglove.PoseInFrame`, `foxglove.FrameTransform`, `foxglove.FrameTransforms` | `json` or `protobuf` |
//!
//! CDR is decoded by hand: a 4-byte encapsulation header (`00 01` little endian, `00 00` big
//! endian; the option bytes are ignored), then XCDR1: each primitive aligned to its own size
//! measured from the end of the header, strings as a `u32` length that counts the NUL.
//! Schema texts are not parsed: the schema *name* fixes the layout (encoding `ros2msg` or
//! `ros2idl`). Foxglove messages are decoded by the crate-private `ingest::mcap_foxglove`: JSON
//! by field name, protobuf dynamically from the `FileDescriptorSet` in the schema record, so
//! the schema is parsed (and its fields checked) when the channel is met, before its messages.
//!
//! The file is **streamed** through the `mcap` crate's sans-io [`LinearReader`], which holds
//! at most one chunk (compressed and decompressed) at a time, never the whole file: a 50 MB
//! file would fit in memory, but a 20-minute 500 Hz recording need not, and the streaming
//! path is no slower because every message is read once, in file order. The reader yields
//! each chunk whole; it is decompressed in one zstd call into a buffer reused from chunk to
//! chunk, and messages are decoded straight out of it, without copies. Chunk CRCs and the data
//! section CRC are checked when the writer recorded them.
//!
//! [`LinearReader`]: mcap::sans_io::LinearReader

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::Read;
use std::path::Path;

use crate::error::{Error, IoContext, Result};
use crate::ingest::case::McapTopics;
pub use crate::ingest::mcap_foxglove::{
    FOXGLOVE_FRAME_TRANSFORM, FOXGLOVE_FRAME_TRANSFORMS, FOXGLOVE_POSE_IN_FRAME,
};
use crate::ingest::mcap_foxglove::{FoxgloveDecoder, FoxglovePose, FoxgloveType};
use crate::ingest::rtde::{canonicalize_rotations, unit_quaternion};
use crate::ingest::stream::{Column, RobotStream, StreamReader, TimeSource};
use mcap::records::{Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// Largest MCAP record (and chunk) the reader buffers; a corrupt length field beyond this is
/// an error instead of a huge allocation. rosbag2 writes 4 MiB chunks by default.
pub const MCAP_RECORD_LIMIT_BYTES: usize = 256 << 20;

/// ROS 2 type of the joint-state topic.
pub const JOINT_STATE: &str = "sensor_msgs/msg/JointState";
/// ROS 2 type of a TCP pose topic.
pub const POSE_STAMPED: &str = "geometry_msgs/msg/PoseStamped";
/// ROS 2 type of a TCP transform topic.
pub const TRANSFORM_STAMPED: &str = "geometry_msgs/msg/TransformStamped";
/// ROS 2 type of `/tf`.
pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";

/// Reads the robot stream from an MCAP file: `sensor_msgs/msg/JointState` on
/// `topics.joint_states` joined with the TCP pose on `topics.tcp_pose`.
///
/// * Time: `header.stamp` ([`TimeSource::HeaderStamp`]). Only when every joint-state stamp is
///   zero (an unset header) is `log_time` used instead, for both topics
///   ([`TimeSource::LogTime`]).
/// * Samples are the joint states, sorted by stamp; a duplicate stamp is an error. Joint names
///   come from the first message; later messages may list the same joints in another order.
///   `velocity` and `effort` are empty in the stream when the first message has none, and
///   must then be empty (or else present) in every message.
/// * TCP: each joint-state sample takes the TCP sample with the same stamp (the same device
///   instant; under the `log_time` fallback the nearest one within half a joint period).
///   Samples without one get NaN. When no stamp at all matches, the topics are not on one
///   clock, which is an error. When the TCP topic is not in the file the TCP columns stay
///   empty (an error with [`Self::require_tcp`]). Rotation `[w, x, y, z]` normalised and
///   in the one sign convention (`w ≥ 0`, `stream::canonical_wxyz`), translation metres → mm.
/// * `tf2_msgs/msg/TFMessage` and `TransformStamped` topics, and their Foxglove counterparts
///   `foxglove.FrameTransforms` and `foxglove.FrameTransform`: the transform whose
///   `child_frame_id` is [`Self::tcp_frame`] is the TCP; without a `tcp_frame`, every message
///   must carry exactly one transform, and all of one child frame.
/// * Foxglove messages (JSON or protobuf): the stamp is the message's `timestamp`.
#[derive(Debug, Clone, PartialEq)]
pub struct McapRobotReader {
    /// Topics of the joint states and the TCP pose.
    pub topics: McapTopics,
    /// `child_frame_id` of the TCP transform on a TF topic (e.g. `tool0`).
    pub tcp_frame: Option<String>,
    /// Fail when the TCP topic is not in the file (default: leave the TCP columns empty).
    pub require_tcp: bool,
}

/// What [`McapRobotReader::read_with_report`] found besides the stream.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct McapReadReport {
    /// Joint-state messages decoded.
    pub joint_messages: usize,
    /// TCP samples decoded (TF messages without the TCP frame do not count).
    pub tcp_samples: usize,
    /// Joint-state samples that found a TCP sample.
    pub tcp_matched: usize,
    /// Whether the TCP topic exists in the file.
    pub tcp_topic_present: bool,
    /// Every topic in the file with its schema name, sorted by topic.
    pub topics: BTreeMap<String, String>,
}

impl McapRobotReader {
    /// A reader of `topics` (TF child frame from `topics.tcp_frame`) with an optional TCP topic.
    pub fn new(topics: McapTopics) -> Self {
        McapRobotReader {
            tcp_frame: topics.tcp_frame.clone(),
            topics,
            require_tcp: false,
        }
    }

    /// Reads `path` and says what was matched.
    pub fn read_with_report(&self, path: &Path) -> Result<(RobotStream, McapReadReport)> {
        if self.topics.joint_states == self.topics.tcp_pose {
            return Err(Error::Config(format!(
                "mcap: joint_states and tcp_pose are the same topic {:?}",
                self.topics.joint_states
            )));
        }
        let mut st = State::new(self, path);
        st.stream()?;
        st.finish()
    }
}

impl StreamReader for McapRobotReader {
    type Output = RobotStream;

    fn read(&self, path: &Path) -> Result<RobotStream> {
        self.read_with_report(path).map(|(s, _)| s)
    }
}

// ---------------------------------------------------------------------------------------
// Channel roles.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TcpKind {
    PoseStamped,
    TransformStamped,
    TfMessage,
    /// A Foxglove schema: the index of its decoder in `State::foxglove`.
    Foxglove(usize),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Joints,
    Tcp(TcpKind),
    Other,
}

struct SchemaInfo {
    name: String,
    encoding: String,
    /// The schema data of a `protobuf` schema (a `FileDescriptorSet`), parsed when a
    /// requested topic uses it; empty for other encodings, whose data is not read.
    data: Vec<u8>,
}

struct ChannelInfo {
    topic: String,
    role: Role,
}

/// Joint-state samples in file order.
#[derive(Default)]
struct Joints {
    names: Option<Vec<String>>,
    has_vel: bool,
    has_eff: bool,
    stamp: Vec<i64>,
    log_time: Vec<u64>,
    seq: Vec<u32>,
    q: Vec<f64>,
    qd: Vec<f64>,
    tau: Vec<f64>,
    /// Reused per message: the stored joint index of each message entry.
    perm: Vec<usize>,
}

/// TCP samples in file order.
#[derive(Default)]
struct Tcp {
    /// Child frames of the TF transforms seen while no `tcp_frame` is set.
    tf_children: std::collections::BTreeSet<String>,
    stamp: Vec<i64>,
    log_time: Vec<u64>,
    seq: Vec<u32>,
    rot: Vec<[f64; 4]>,
    pos: Vec<[f64; 3]>,
}

struct State<'r> {
    reader: &'r McapRobotReader,
    path: &'r Path,
    schemas: HashMap<u16, SchemaInfo>,
    channels: HashMap<u16, ChannelInfo>,
    topics: BTreeMap<String, String>,
    joints: Joints,
    tcp: Tcp,
    tcp_present: bool,
    joints_present: bool,
    messages: u64,
    /// Decoders of the Foxglove channels ([`TcpKind::Foxglove`] indexes them).
    foxglove: Vec<FoxgloveDecoder>,
    /// Reused per Foxglove message: its decoded poses.
    fox_poses: Vec<FoxglovePose>,
}

fn read_some(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    loop {
        match file.read(buf) {
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            r => return r,
        }
    }
}

/// Decompresses chunks into one buffer reused from chunk to chunk.
#[derive(Default)]
struct ChunkBuffer {
    zstd: Option<zstd::bulk::Decompressor<'static>>,
    out: Vec<u8>,
}

impl ChunkBuffer {
    /// The chunk's records, decompressed and checked against its size and CRC.
    fn decompress<'a>(
        &'a mut self,
        header: &mcap::records::ChunkHeader,
        data: &'a [u8],
    ) -> std::result::Result<&'a [u8], String> {
        let size = usize::try_from(header.uncompressed_size)
            .ok()
            .filter(|&n| n <= MCAP_RECORD_LIMIT_BYTES)
            .ok_or_else(|| {
                format!(
                    "chunk of {} bytes uncompressed is larger than the {MCAP_RECORD_LIMIT_BYTES}-byte limit",
                    header.uncompressed_size
                )
            })?;
        let records: &[u8] = match header.compression.as_str() {
            "" => data,
            "zstd" => {
                let dec = match &mut self.zstd {
                    Some(d) => d,
                    None => self.zstd.insert(
                        zstd::bulk::Decompressor::new()
                            .map_err(|e| format!("cannot start zstd: {e}"))?,
                    ),
                };
                self.out.clear();
                self.out.reserve(size);
                dec.decompress_to_buffer(data, &mut self.out)
                    .map_err(|e| format!("corrupt MCAP: zstd chunk does not decompress: {e}"))?;
                &self.out
            }
            "lz4" => {
                // The LZ4 frame format (what MCAP writers produce), read at most one byte
                // past the declared size so a longer chunk is caught below.
                use std::io::Read as _;
                self.out.clear();
                self.out.reserve(size);
                lz4_flex::frame::FrameDecoder::new(data)
                    .take(size as u64 + 1)
                    .read_to_end(&mut self.out)
                    .map_err(|e| format!("corrupt MCAP: lz4 chunk does not decompress: {e}"))?;
                &self.out
            }
            c => {
                return Err(format!(
                    "chunk compression `{c}` is not supported (this build reads zstd, lz4 and \
                     uncompressed chunks)"
                ));
            }
        };
        if records.len() != size {
            return Err(format!(
                "corrupt MCAP: chunk holds {} bytes, its header says {size}",
                records.len()
            ));
        }
        if header.uncompressed_crc != 0 {
            let crc = crc32fast::hash(records);
            if crc != header.uncompressed_crc {
                return Err(format!(
                    "corrupt MCAP: chunk CRC {crc:08x}, its header says {:08x}",
                    header.uncompressed_crc
                ));
            }
        }
        Ok(records)
    }
}

impl<'r> State<'r> {
    fn new(reader: &'r McapRobotReader, path: &'r Path) -> Self {
        State {
            reader,
            path,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            topics: BTreeMap::new(),
            joints: Joints::default(),
            tcp: Tcp::default(),
            tcp_present: false,
            joints_present: false,
            messages: 0,
            foxglove: Vec::new(),
            fox_poses: Vec::new(),
        }
    }

    fn mcap_error(&self, e: mcap::McapError) -> Error {
        let record = format!("after {} messages", self.messages);
        let message = match e {
            mcap::McapError::Io(io) => return Error::io(self.path, io),
            mcap::McapError::UnexpectedEof => {
                "the file ends in the middle of a record (truncated MCAP)".to_string()
            }
            mcap::McapError::UnsupportedCompression(c) => format!(
                "chunk compression `{c}` is not supported (this build reads zstd, lz4 and \
                 uncompressed chunks)"
            ),
            other => format!("corrupt MCAP: {other}"),
        };
        Error::at_record(self.path, record, message)
    }

    /// Reads every record of the file in order. The linear reader yields chunks whole;
    /// each is decompressed in one call into a buffer reused across chunks (streaming
    /// decompression record by record costs a third more) and its records are walked in place.
    fn stream(&mut self) -> Result<()> {
        let path = self.path;
        let mut file = File::open(path).at(path)?;
        let mut lr = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_emit_chunks(true)
                .with_validate_data_section_crc(true)
                .with_record_length_limit(MCAP_RECORD_LIMIT_BYTES),
        );
        let mut chunk = ChunkBuffer::default();
        let mut summary = false;
        while let Some(event) = lr.next_event() {
            let event = match event {
                Ok(ev) => ev,
                Err(e) => return Err(self.mcap_error(e)),
            };
            match event {
                LinearReadEvent::ReadRequest(n) => {
                    let buf = lr.insert(n);
                    let got = read_some(&mut file, buf).at(path)?;
                    lr.notify_read(got);
                }
                LinearReadEvent::Record { opcode, data } => {
                    // Summary records repeat the data section's schemas and channels.
                    if summary {
                        continue;
                    }
                    match opcode {
                        op::DATA_END => summary = true,
                        op::CHUNK => {
                            let Record::Chunk { header, data } =
                                mcap::parse_record(opcode, data).map_err(|e| self.mcap_error(e))?
                            else {
                                continue;
                            };
                            let records = chunk
                                .decompress(&header, &data)
                                .map_err(|why| self.chunk_error(&header, why))?;
                            self.chunk_records(&header, records)?;
                        }
                        op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                            let rec =
                                mcap::parse_record(opcode, data).map_err(|e| self.mcap_error(e))?;
                            self.record(rec)?;
                        }
                        _ => {}
                    }
                }
            }
        }
        Ok(())
    }

    fn chunk_error(&self, header: &mcap::records::ChunkHeader, why: String) -> Error {
        Error::at_record(
            self.path,
            format!(
                "chunk of log_time {}..{} after {} messages",
                header.message_start_time, header.message_end_time, self.messages
            ),
            why,
        )
    }

    /// The records of a decompressed chunk: opcode, `u64` length, body, back to back.
    fn chunk_records(&mut self, header: &mcap::records::ChunkHeader, mut b: &[u8]) -> Result<()> {
        while !b.is_empty() {
            let Some((&opcode, rest)) = b.split_first() else {
                break;
            };
            let len = rest
                .get(..8)
                .map(|l| u64::from_le_bytes(l.try_into().unwrap_or_default()))
                .and_then(|l| usize::try_from(l).ok())
                .filter(|&l| l <= rest.len() - 8);
            let Some(len) = len else {
                return Err(self.chunk_error(
                    header,
                    format!(
                        "corrupt MCAP: a record (opcode 0x{opcode:02x}) runs past the end of its chunk"
                    ),
                ));
            };
            let body = &rest[8..8 + len];
            b = &rest[8 + len..];
            if matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
                let rec = mcap::parse_record(opcode, body).map_err(|e| self.mcap_error(e))?;
                self.record(rec)?;
            }
        }
        Ok(())
    }

    fn record(&mut self, rec: Record<'_>) -> Result<()> {
        match rec {
            Record::Schema { header, data } => {
                if header.id == 0 {
                    return Err(Error::at_record(
                        self.path,
                        format!("schema {:?}", header.name),
                        "schema id 0 is reserved",
                    ));
                }
                self.schemas.insert(
                    header.id,
                    SchemaInfo {
                        data: if header.encoding == "protobuf" {
                            data.into_owned()
                        } else {
                            Vec::new()
                        },
                        name: header.name,
                        encoding: header.encoding,
                    },
                );
            }
            Record::Channel(ch) => {
                if self.channels.contains_key(&ch.id) {
                    return Ok(());
                }
                let (schema_name, schema_encoding) = match ch.schema_id {
                    0 => (String::new(), String::new()),
                    id => match self.schemas.get(&id) {
                        Some(s) => (s.name.clone(), s.encoding.clone()),
                        None => {
                            return Err(Error::at_record(
                                self.path,
                                format!("topic {}", ch.topic),
                                format!("channel {} references unknown schema {id}", ch.id),
                            ));
                        }
                    },
                };
                let role = self.role(
                    &ch.topic,
                    ch.schema_id,
                    &schema_name,
                    &schema_encoding,
                    &ch.message_encoding,
                )?;
                let shown = if schema_name.is_empty() {
                    "(no schema)".to_string()
                } else {
                    schema_name
                };
                self.topics.entry(ch.topic.clone()).or_insert(shown);
                self.channels.insert(
                    ch.id,
                    ChannelInfo {
                        topic: ch.topic,
                        role,
                    },
                );
            }
            Record::Message { header, data } => {
                self.messages += 1;
                let Some(ch) = self.channels.get(&header.channel_id) else {
                    return Err(Error::at_record(
                        self.path,
                        format!(
                            "message sequence {} (log_time {})",
                            header.sequence, header.log_time
                        ),
                        format!("unknown channel id {}", header.channel_id),
                    ));
                };
                let role = ch.role;
                let res = match role {
                    Role::Other => Ok(()),
                    Role::Joints => self.joint_state(&data, header.sequence, header.log_time),
                    Role::Tcp(kind) => {
                        self.tcp_sample(kind, &data, header.sequence, header.log_time)
                    }
                };
                if let Err(why) = res {
                    let topic = self
                        .channels
                        .get(&header.channel_id)
                        .map(|c| c.topic.as_str());
                    return Err(Error::at_record(
                        self.path,
                        format!(
                            "topic {} message sequence {} (log_time {})",
                            topic.unwrap_or("?"),
                            header.sequence,
                            header.log_time
                        ),
                        why,
                    ));
                }
            }
            _ => {}
        }
        Ok(())
    }

    /// Decides how to decode a channel; a requested topic with a schema or encoding this
    /// reader does not know is an error right away.
    fn role(
        &mut self,
        topic: &str,
        schema_id: u16,
        schema: &str,
        schema_encoding: &str,
        encoding: &str,
    ) -> Result<Role> {
        let t = &self.reader.topics;
        let ros2 = matches!(schema_encoding, "ros2msg" | "ros2idl");
        let unsupported = |what: &str, expected: &str| {
            Error::at_record(
                self.path,
                format!("topic {topic}"),
                format!(
                    "{what} topic has schema {schema:?} (schema encoding {schema_encoding:?}) \
                     with message encoding {encoding:?}; this reader decodes {expected}"
                ),
            )
        };
        if topic == t.joint_states {
            self.joints_present = true;
            if schema == JOINT_STATE && encoding == "cdr" && ros2 {
                return Ok(Role::Joints);
            }
            return Err(unsupported(
                "the joint-state",
                "sensor_msgs/msg/JointState as cdr (ros2msg/ros2idl schema)",
            ));
        }
        if topic == t.tcp_pose {
            self.tcp_present = true;
            let fox = FoxgloveType::from_schema_name(schema);
            let kind = match (schema, encoding, fox) {
                (POSE_STAMPED, "cdr", _) if ros2 => TcpKind::PoseStamped,
                (TRANSFORM_STAMPED, "cdr", _) if ros2 => TcpKind::TransformStamped,
                (TF_MESSAGE, "cdr", _) if ros2 => TcpKind::TfMessage,
                (_, "json", Some(ty)) if schema_encoding != "protobuf" => {
                    self.foxglove.push(FoxgloveDecoder::Json(ty));
                    TcpKind::Foxglove(self.foxglove.len() - 1)
                }
                (_, "protobuf", Some(ty)) if schema_encoding == "protobuf" => {
                    let data = self
                        .schemas
                        .get(&schema_id)
                        .map_or(&[][..], |s| s.data.as_slice());
                    let dec = FoxgloveDecoder::protobuf(ty, data).map_err(|why| {
                        Error::at_record(
                            self.path,
                            format!("topic {topic} (schema id {schema_id})"),
                            why,
                        )
                    })?;
                    self.foxglove.push(dec);
                    TcpKind::Foxglove(self.foxglove.len() - 1)
                }
                _ => {
                    return Err(unsupported(
                        "the TCP",
                        "geometry_msgs/msg/PoseStamped, geometry_msgs/msg/TransformStamped or \
                         tf2_msgs/msg/TFMessage as cdr, or foxglove.PoseInFrame, \
                         foxglove.FrameTransform or foxglove.FrameTransforms as json or \
                         protobuf (protobuf schema)",
                    ));
                }
            };
            return Ok(Role::Tcp(kind));
        }
        Ok(Role::Other)
    }

    fn joint_state(
        &mut self,
        data: &[u8],
        seq: u32,
        log_time: u64,
    ) -> std::result::Result<(), String> {
        let mut c = Cdr::new(data)?;
        let stamp = c.stamp()?;
        c.string()?; // frame_id
        let j = &mut self.joints;
        let n_names = c.seq_len(4)?;
        let first = j.names.is_none();
        if first {
            let mut names = Vec::with_capacity(n_names);
            for _ in 0..n_names {
                names.push(c.string()?.to_string());
            }
            j.names = Some(names);
            j.perm = (0..n_names).collect();
        } else {
            let stored = j.names.as_deref().unwrap_or_default();
            if n_names != stored.len() {
                return Err(format!(
                    "{n_names} joint names, the first message had {}",
                    stored.len()
                ));
            }
            for k in 0..n_names {
                // Fast path: the same bytes as the first message's (valid UTF-8) name.
                let raw = c.string_bytes()?;
                let at = if stored[k].as_bytes() == raw {
                    k
                } else {
                    let at = c.pos - raw.len() - 1;
                    let name = std::str::from_utf8(raw)
                        .map_err(|_| format!("corrupt CDR: string at offset {at} is not UTF-8"))?;
                    stored.iter().position(|s| s == name).ok_or_else(|| {
                        format!("joint {name:?} is not among the first message's joints {stored:?}")
                    })?
                };
                j.perm[k] = at;
            }
        }
        let n_pos = c.seq_len(8)?;
        let n = if first && n_names == 0 {
            // Unnamed joints: q0, q1, …
            j.names = Some((0..n_pos).map(|i| format!("q{i}")).collect());
            j.perm = (0..n_pos).collect();
            n_pos
        } else {
            j.names.as_ref().map_or(0, |v| v.len())
        };
        if n_pos != n {
            return Err(format!("{n_pos} positions for {n} joints"));
        }
        let base = j.q.len();
        j.q.resize(base + n, f64::NAN);
        let (q, perm) = (&mut j.q[base..], &j.perm);
        c.f64s(n, |k, v| q[perm[k]] = v)?;
        for (what, has, out) in [
            ("velocity", &mut j.has_vel, &mut j.qd),
            ("effort", &mut j.has_eff, &mut j.tau),
        ] {
            let m = c.seq_len(8)?;
            if first {
                *has = m > 0;
            }
            let want = if *has { n } else { 0 };
            if m != want {
                return Err(format!(
                    "{m} {what} values, expected {want} (as in the first message)"
                ));
            }
            if m > 0 {
                let base = out.len();
                out.resize(base + n, f64::NAN);
                let (o, perm) = (&mut out[base..], &j.perm);
                c.f64s(n, |k, v| o[perm[k]] = v)?;
            }
        }
        j.stamp.push(stamp);
        j.log_time.push(log_time);
        j.seq.push(seq);
        Ok(())
    }

    /// Without a `tcp_frame`, the TF transforms must all be of one child frame: more than
    /// one is an error that names them and the setting that chooses.
    fn tf_child(&mut self, child: &str) -> std::result::Result<(), String> {
        let seen = &mut self.tcp.tf_children;
        if !seen.contains(child) {
            seen.insert(child.to_string());
        }
        if seen.len() > 1 {
            let list: Vec<&str> = seen.iter().map(String::as_str).collect();
            return Err(format!(
                "transforms of several child frames ({}): set the TCP's with `tcp_frame` in \
                 case.toml's [mcap] table",
                list.join(", ")
            ));
        }
        Ok(())
    }

    /// The TCP pose of a Foxglove message: the one pose of a `PoseInFrame`, or the transform
    /// of child frame `tcp_frame` (the only one, without a `tcp_frame`).
    fn foxglove_sample(
        &mut self,
        decoder: usize,
        data: &[u8],
        poses: &mut Vec<FoxglovePose>,
    ) -> std::result::Result<Option<(i64, [f64; 7])>, String> {
        let Some(dec) = self.foxglove.get(decoder) else {
            return Err(format!("no Foxglove decoder {decoder}"));
        };
        let ty = dec.ty();
        dec.decode(data, poses)?;
        if !ty.has_child_frames() {
            return Ok(poses.first().map(|p| (p.stamp_ns, p.pose)));
        }
        let want = self.reader.tcp_frame.as_deref();
        if want.is_none() && poses.len() > 1 {
            return Err(format!(
                "a {} with {} transforms: set the TCP child frame (tcp_frame)",
                ty.name(),
                poses.len()
            ));
        }
        let mut hit = None;
        for p in poses.iter() {
            let child = p.child_frame_id.as_deref().unwrap_or_default();
            if want.is_none() {
                self.tf_child(child)?;
            }
            if want.is_none_or(|w| w == child) {
                if hit.is_some() {
                    return Err(format!("two transforms of child frame {child:?}"));
                }
                hit = Some((p.stamp_ns, p.pose));
            }
        }
        Ok(hit)
    }

    fn tcp_sample(
        &mut self,
        kind: TcpKind,
        data: &[u8],
        seq: u32,
        log_time: u64,
    ) -> std::result::Result<(), String> {
        let want = self.reader.tcp_frame.as_deref();
        let found: Option<(i64, [f64; 7])> = match kind {
            TcpKind::PoseStamped => {
                let mut c = Cdr::new(data)?;
                let stamp = c.stamp()?;
                c.string()?;
                Some((stamp, c.f64x7()?))
            }
            TcpKind::TransformStamped => {
                let mut c = Cdr::new(data)?;
                let stamp = c.stamp()?;
                c.string()?;
                let child = c.string()?;
                let v = c.f64x7()?;
                if want.is_none() {
                    self.tf_child(child)?;
                }
                want.is_none_or(|w| w == child).then_some((stamp, v))
            }
            TcpKind::TfMessage => {
                let mut c = Cdr::new(data)?;
                let n = c.seq_len(4)?;
                if want.is_none() && n > 1 {
                    return Err(format!(
                        "a TFMessage with {n} transforms: set the TCP child frame (tcp_frame)"
                    ));
                }
                let mut hit = None;
                for _ in 0..n {
                    let stamp = c.stamp()?;
                    c.string()?;
                    let child = c.string()?;
                    let v = c.f64x7()?;
                    if want.is_none() {
                        self.tf_child(child)?;
                    }
                    if want.is_none_or(|w| w == child) {
                        if hit.is_some() {
                            return Err(format!("two transforms of child frame {child:?}"));
                        }
                        hit = Some((stamp, v));
                    }
                }
                hit
            }
            TcpKind::Foxglove(i) => {
                let mut poses = std::mem::take(&mut self.fox_poses);
                let found = self.foxglove_sample(i, data, &mut poses);
                self.fox_poses = poses;
                found?
            }
        };
        let Some((stamp, v)) = found else {
            return Ok(());
        };
        if v.iter().any(|x| !x.is_finite()) {
            return Err(format!("non-finite pose {v:?}"));
        }
        let rot =
            unit_quaternion([v[6], v[3], v[4], v[5]]).map_err(|e| format!("orientation: {e}"))?;
        self.tcp.stamp.push(stamp);
        self.tcp.log_time.push(log_time);
        self.tcp.seq.push(seq);
        self.tcp.rot.push(rot);
        self.tcp
            .pos
            .push([v[0] * 1000.0, v[1] * 1000.0, v[2] * 1000.0]);
        Ok(())
    }

    fn finish(self) -> Result<(RobotStream, McapReadReport)> {
        let path = self.path;
        let t = &self.reader.topics;
        let listing = || {
            if self.topics.is_empty() {
                "the file has no channels".to_string()
            } else {
                let all: Vec<String> = self
                    .topics
                    .iter()
                    .map(|(k, v)| format!("{k} ({v})"))
                    .collect();
                format!("the file has: {}", all.join(", "))
            }
        };
        if !self.joints_present {
            return Err(Error::at_record(
                path,
                format!("topic {}", t.joint_states),
                format!("the joint-state topic is not in the file; {}", listing()),
            ));
        }
        if !self.tcp_present && self.reader.require_tcp {
            return Err(Error::at_record(
                path,
                format!("topic {}", t.tcp_pose),
                format!("the TCP topic is not in the file; {}", listing()),
            ));
        }
        let Joints {
            names,
            stamp,
            log_time,
            seq,
            q,
            qd,
            tau,
            ..
        } = self.joints;
        let n = names.as_ref().map_or(0, |v| v.len());
        let use_log_time = stamp.len() > 1 && stamp.iter().all(|&s| s == 0);
        let to_i64 = |v: &[u64]| -> Result<Vec<i64>> {
            v.iter()
                .map(|&x| {
                    i64::try_from(x).map_err(|_| {
                        Error::invalid(path, format!("log_time {x} does not fit in i64 ns"))
                    })
                })
                .collect()
        };
        let (jt, tt) = if use_log_time {
            (to_i64(&log_time)?, to_i64(&self.tcp.log_time)?)
        } else {
            (stamp, self.tcp.stamp)
        };

        // Joint samples in stamp order; duplicates are errors.
        let order = sorted_order(&jt);
        check_unique(path, &t.joint_states, &jt, &order, &seq)?;
        let mut out = RobotStream {
            source: path.to_path_buf(),
            time_source: Some(if use_log_time {
                TimeSource::LogTime
            } else {
                TimeSource::HeaderStamp
            }),
            joint_names: names.unwrap_or_default(),
            ..Default::default()
        };
        out.t_dev_ns = order.iter().map(|&i| jt[i]).collect();
        if !use_log_time {
            let arrival = to_i64(&log_time)?;
            out.arrival_ns = order.iter().map(|&i| arrival[i]).collect();
        }
        let gather = |v: &[f64]| -> Column<f64> {
            if v.is_empty() {
                return Column::new();
            }
            let mut o = Column::with_capacity(v.len());
            for &i in &order {
                o.extend_from_slice(&v[i * n..(i + 1) * n]);
            }
            o
        };
        out.q_rad = gather(&q);
        out.qd_rad_s = gather(&qd);
        out.tau_nm = gather(&tau);

        let mut report = McapReadReport {
            joint_messages: out.len(),
            tcp_samples: tt.len(),
            tcp_matched: 0,
            tcp_topic_present: self.tcp_present,
            topics: self.topics.clone(),
        };
        if !tt.is_empty() && !out.is_empty() {
            let torder = sorted_order(&tt);
            check_unique(path, &t.tcp_pose, &tt, &torder, &self.tcp.seq)?;
            let ts: Vec<i64> = torder.iter().map(|&i| tt[i]).collect();
            let tol = if use_log_time {
                median_step(&out.t_dev_ns) / 2
            } else {
                0
            };
            let nan4 = [f64::NAN; 4];
            let nan3 = [f64::NAN; 3];
            out.tcp_rotation_wxyz = Column::with_capacity(out.len());
            out.tcp_translation_mm = Column::with_capacity(out.len());
            let mut k = 0usize;
            for &t_j in &out.t_dev_ns {
                while k + 1 < ts.len() && ts[k + 1] <= t_j {
                    k += 1;
                }
                // Nearest of ts[k] (≤ t_j, or the first) and ts[k + 1].
                let mut best = k;
                if k + 1 < ts.len() && (ts[k + 1] - t_j).abs() < (ts[k] - t_j).abs() {
                    best = k + 1;
                }
                if (ts[best] - t_j).abs() <= tol {
                    let i = torder[best];
                    out.tcp_rotation_wxyz.push(self.tcp.rot[i]);
                    out.tcp_translation_mm.push(self.tcp.pos[i]);
                    report.tcp_matched += 1;
                } else {
                    out.tcp_rotation_wxyz.push(nan4);
                    out.tcp_translation_mm.push(nan3);
                }
            }
            if report.tcp_matched == 0 {
                return Err(Error::at_record(
                    path,
                    format!("topic {}", t.tcp_pose),
                    format!(
                        "no TCP stamp equals a stamp of {} ({} joint states, {} TCP samples, \
                         first stamps {} and {} ns): the topics are not stamped by one clock",
                        t.joint_states,
                        out.len(),
                        ts.len(),
                        out.t_dev_ns[0],
                        ts[0]
                    ),
                ));
            }
            canonicalize_rotations(&mut out.tcp_rotation_wxyz);
        }
        Ok((out, report))
    }
}

fn sorted_order(t: &[i64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..t.len()).collect();
    if t.windows(2).any(|w| w[1] < w[0]) {
        order.sort_by_key(|&i| t[i]);
    }
    order
}

fn check_unique(path: &Path, topic: &str, t: &[i64], order: &[usize], seq: &[u32]) -> Result<()> {
    for w in order.windows(2) {
        if t[w[0]] == t[w[1]] {
            return Err(Error::at_record(
                path,
                format!("topic {topic} message sequence {}", seq[w[1]]),
                format!(
                    "duplicate stamp {} ns (also message sequence {})",
                    t[w[1]], seq[w[0]]
                ),
            ));
        }
    }
    Ok(())
}

fn median_step(t: &[i64]) -> i64 {
    let mut d: Vec<i64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    if d.is_empty() {
        return 0;
    }
    let mid = d.len() / 2;
    *d.select_nth_unstable(mid).1
}

/// A stamp of whole seconds and nanoseconds (below 1e9) as ns.
pub(crate) fn time_ns(sec: i64, nanosec: u32) -> std::result::Result<i64, String> {
    if nanosec >= 1_000_000_000 {
        return Err(format!("stamp nanosec {nanosec} is not below 1e9"));
    }
    sec.checked_mul(1_000_000_000)
        .and_then(|s| s.checked_add(nanosec as i64))
        .ok_or_else(|| format!("stamp {sec} s does not fit in i64 ns"))
}

// ---------------------------------------------------------------------------------------
// CDR (XCDR1) cursor.

/// A bounds-checked CDR reader; alignment is relative to the end of the 4-byte header.
struct Cdr<'a> {
    b: &'a [u8],
    pos: usize,
    be: bool,
}

impl<'a> Cdr<'a> {
    fn new(b: &'a [u8]) -> std::result::Result<Self, String> {
        let be = match b {
            [0x00, 0x01, _, _, ..] => false,
            [0x00, 0x00, _, _, ..] => true,
            [0x00, 0x02 | 0x03, _, _, ..] => {
                return Err("parameter-list CDR (PL_CDR) is not supported".into());
            }
            [0x00, k @ 0x06..=0x0b, _, _, ..] => {
                return Err(format!(
                    "XCDR2 encapsulation 0x00{k:02x} is not supported (XCDR1 only)"
                ));
            }
            [0x28, 0xb5, 0x2f, 0xfd, ..] => {
                return Err(
                    "the payload is zstd-compressed (magic 28 b5 2f fd), not CDR: the \
                            recorder compressed each message; record with chunk compression \
                            instead, or decompress the payloads first"
                        .into(),
                );
            }
            [0x04, 0x22, 0x4d, 0x18, ..] => {
                return Err(
                    "the payload is lz4-compressed (frame magic 04 22 4d 18), not CDR: \
                            the recorder compressed each message; record with chunk \
                            compression instead, or decompress the payloads first"
                        .into(),
                );
            }
            [a, b, _, _, ..] => {
                return Err(format!("unknown CDR encapsulation {a:02x} {b:02x}"));
            }
            _ => {
                return Err(format!(
                    "truncated CDR: {} bytes, no encapsulation header",
                    b.len()
                ));
            }
        };
        Ok(Cdr { b, pos: 4, be })
    }

    /// The next `n` bytes after padding to `align` (a power of two) from the header's end.
    #[inline]
    fn take_aligned(&mut self, n: usize, align: usize) -> std::result::Result<&'a [u8], String> {
        debug_assert!(align.is_power_of_two());
        let start = ((self.pos - 4 + align - 1) & !(align - 1)) + 4;
        match start.checked_add(n).filter(|&e| e <= self.b.len()) {
            Some(end) => {
                self.pos = end;
                Ok(&self.b[start..end])
            }
            None => Err(format!(
                "truncated CDR: needs {n} bytes at offset {start}, the message has {}",
                self.b.len()
            )),
        }
    }

    /// One primitive of `n` bytes (aligned to its size).
    #[inline]
    fn take(&mut self, n: usize) -> std::result::Result<&'a [u8], String> {
        self.take_aligned(n, n)
    }

    /// `count` consecutive `f64`s (one alignment, one bounds check), converted into `put`.
    #[inline]
    fn f64s(
        &mut self,
        count: usize,
        mut put: impl FnMut(usize, f64),
    ) -> std::result::Result<(), String> {
        if count == 0 {
            return Ok(()); // an empty run is not aligned (XCDR1 pads only before data)
        }
        let bytes = self.take_aligned(count.saturating_mul(8), 8)?;
        for (k, c) in bytes.chunks_exact(8).enumerate() {
            let a: [u8; 8] = c.try_into().unwrap_or_default();
            put(
                k,
                if self.be {
                    f64::from_be_bytes(a)
                } else {
                    f64::from_le_bytes(a)
                },
            );
        }
        Ok(())
    }

    fn u32(&mut self) -> std::result::Result<u32, String> {
        let s = self.take(4)?;
        let a = [s[0], s[1], s[2], s[3]];
        Ok(if self.be {
            u32::from_be_bytes(a)
        } else {
            u32::from_le_bytes(a)
        })
    }

    fn i32(&mut self) -> std::result::Result<i32, String> {
        self.u32().map(|v| v as i32)
    }

    fn f64x7(&mut self) -> std::result::Result<[f64; 7], String> {
        let mut v = [0.0; 7];
        self.f64s(7, |k, x| v[k] = x)?;
        Ok(v)
    }

    /// `builtin_interfaces/Time` as ns.
    fn stamp(&mut self) -> std::result::Result<i64, String> {
        let sec = self.i32()?;
        let nanosec = self.u32()?;
        time_ns(sec as i64, nanosec)
    }

    fn string(&mut self) -> std::result::Result<&'a str, String> {
        let start = self.pos;
        let bytes = self.string_bytes()?;
        std::str::from_utf8(bytes)
            .map_err(|_| format!("corrupt CDR: string at offset {start} is not UTF-8"))
    }

    /// A string's bytes without its NUL, not yet checked to be UTF-8 (for comparing against
    /// names already validated).
    #[inline]
    fn string_bytes(&mut self) -> std::result::Result<&'a [u8], String> {
        let n = self.u32()? as usize;
        if n == 0 {
            return Ok(b"");
        }
        let start = self.pos;
        let end = start
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or_else(|| {
                format!(
                    "truncated CDR: a string of {n} bytes at offset {start}, the message has {}",
                    self.b.len()
                )
            })?;
        let bytes = &self.b[start..end];
        self.pos = end;
        match bytes.split_last() {
            Some((&0, text)) => Ok(text),
            _ => Err(format!(
                "corrupt CDR: string at offset {start} lacks its NUL"
            )),
        }
    }

    /// A sequence length, checked against the bytes left (`min_elem` bytes per element).
    fn seq_len(&mut self, min_elem: usize) -> std::result::Result<usize, String> {
        let n = self.u32()? as usize;
        let left = self.b.len() - self.pos;
        if n.saturating_mul(min_elem) > left {
            return Err(format!(
                "corrupt CDR: a sequence of {n} elements at offset {} does not fit in the {left} bytes left",
                self.pos
            ));
        }
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::rtde::RtdeCsvReader;
    use std::borrow::Cow;
    use std::path::PathBuf;

    fn fixture() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny")
    }

    fn topics() -> McapTopics {
        McapTopics {
            joint_states: "/joint_states".into(),
            tcp_pose: "/tcp_pose".into(),
            tcp_frame: None,
        }
    }

    #[test]
    fn fixture_mcap_equals_rtde_csv() {
        let case = fixture();
        let truth = crate::synth::read_truth(&case).unwrap();
        let (m, report) = McapRobotReader::new(topics())
            .read_with_report(&case.join("robot/robot.mcap"))
            .unwrap();
        let c = RtdeCsvReader::ur_rtde()
            .read(&case.join("robot/rtde.csv"))
            .unwrap();
        assert_eq!(m.len(), truth.robot.samples);
        assert_eq!(c.len(), truth.robot.samples);
        assert_eq!(report.tcp_matched, m.len());
        assert_eq!(m.time_source, Some(TimeSource::HeaderStamp));
        assert_eq!(m.joint_names[0], "shoulder_pan_joint");
        assert_eq!(m.t_dev_ns, c.t_dev_ns);
        // The CSV has 7 decimals: rad to 5e-8, m to 5e-8 (5e-5 mm).
        let close = |a: &[f64], b: &[f64], tol: f64, what: &str| {
            assert_eq!(a.len(), b.len(), "{what}");
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs {y}");
            }
        };
        close(&m.q_rad, &c.q_rad, 1e-7, "q");
        close(&m.qd_rad_s, &c.qd_rad_s, 1e-7, "qd");
        close(
            &m.tau_nm,
            &c.tau_nm,
            1e-7,
            "tau (MCAP effort = RTDE target_moment)",
        );
        for k in 0..m.len() {
            let (a, b) = (m.tcp_rotation_wxyz[k], c.tcp_rotation_wxyz[k]);
            // Same sign convention in both readers: compare components directly.
            let dot: f64 = (0..4).map(|i| a[i] * b[i]).sum();
            let angle = 2.0 * dot.clamp(-1.0, 1.0).acos();
            assert!(angle < 1e-6, "sample {k}: rotation differs by {angle} rad");
            close(&a, &b, 1e-6, "rotation");
            close(
                &m.tcp_translation_mm[k],
                &c.tcp_translation_mm[k],
                1e-3,
                "translation",
            );
        }
        assert!(m.digital_out.is_empty());
    }

    /// Writes an MCAP with `schema`/`encoding` on `topic` plus a good joint-state channel.
    fn write_mcap(
        path: &Path,
        channels: &[(&str, &str, &str, &str)],
        payloads: &[(usize, Vec<u8>, u64)],
    ) {
        let file = std::io::BufWriter::new(File::create(path).unwrap());
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .create(file)
            .unwrap();
        let mut ids = Vec::new();
        for (topic, schema, schema_enc, msg_enc) in channels {
            let s = w.add_schema(schema, schema_enc, b"").unwrap();
            ids.push(w.add_channel(s, topic, msg_enc, &BTreeMap::new()).unwrap());
        }
        for (seq, (ch, data, t)) in payloads.iter().enumerate() {
            let h = mcap::records::MessageHeader {
                channel_id: ids[*ch],
                sequence: seq as u32 + 1,
                log_time: *t,
                publish_time: *t,
            };
            w.write_to_known_channel(&h, data).unwrap();
        }
        w.finish().unwrap();
    }

    fn cdr_le() -> Vec<u8> {
        vec![0, 1, 0, 0]
    }
    fn pad(b: &mut Vec<u8>, n: usize) {
        while !(b.len() - 4).is_multiple_of(n) {
            b.push(0);
        }
    }
    fn put_u32(b: &mut Vec<u8>, v: u32) {
        pad(b, 4);
        b.extend_from_slice(&v.to_le_bytes());
    }
    fn put_f64(b: &mut Vec<u8>, v: f64) {
        pad(b, 8);
        b.extend_from_slice(&v.to_le_bytes());
    }
    fn put_str(b: &mut Vec<u8>, s: &str) {
        put_u32(b, s.len() as u32 + 1);
        b.extend_from_slice(s.as_bytes());
        b.push(0);
    }
    fn joint_state(
        sec: u32,
        nsec: u32,
        names: &[&str],
        pos: &[f64],
        vel: &[f64],
        eff: &[f64],
    ) -> Vec<u8> {
        let mut b = cdr_le();
        put_u32(&mut b, sec);
        put_u32(&mut b, nsec);
        put_str(&mut b, "base");
        put_u32(&mut b, names.len() as u32);
        for n in names {
            put_str(&mut b, n);
        }
        for arr in [pos, vel, eff] {
            put_u32(&mut b, arr.len() as u32);
            for &v in arr {
                put_f64(&mut b, v);
            }
        }
        b
    }
    fn tf(sec: u32, transforms: &[(&str, [f64; 7])]) -> Vec<u8> {
        let mut b = cdr_le();
        put_u32(&mut b, transforms.len() as u32);
        for (child, v) in transforms {
            put_u32(&mut b, sec);
            put_u32(&mut b, 0);
            put_str(&mut b, "base");
            put_str(&mut b, child);
            for &x in v {
                put_f64(&mut b, x);
            }
        }
        b
    }

    fn tmp(dir: &tempfile::TempDir, name: &str) -> PathBuf {
        dir.path().join(name)
    }

    #[test]
    fn unknown_schema_on_requested_topic_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = tmp(&dir, "unknown.mcap");
        write_mcap(
            &p,
            &[
                ("/joint_states", JOINT_STATE, "ros2msg", "cdr"),
                (
                    "/tcp_pose",
                    "geometry_msgs/msg/PoseWithCovarianceStamped",
                    "ros2msg",
                    "cdr",
                ),
            ],
            &[(0, joint_state(1, 0, &["a"], &[0.5], &[], &[]), 10)],
        );
        let e = McapRobotReader::new(topics())
            .read(&p)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unknown.mcap")
                && e.contains("/tcp_pose")
                && e.contains("PoseWithCovarianceStamped"),
            "{e}"
        );
        // Unknown message encoding.
        let p = tmp(&dir, "enc.mcap");
        write_mcap(
            &p,
            &[("/joint_states", JOINT_STATE, "ros2msg", "protobuf")],
            &[],
        );
        let e = McapRobotReader::new(topics())
            .read(&p)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/joint_states") && e.contains("\"protobuf\""),
            "{e}"
        );
    }

    #[test]
    fn absent_topics() {
        let dir = tempfile::tempdir().unwrap();
        let p = tmp(&dir, "absent.mcap");
        write_mcap(
            &p,
            &[
                ("/robot/joint_states", JOINT_STATE, "ros2msg", "cdr"),
                ("/camera/image", "sensor_msgs/msg/Image", "ros2msg", "cdr"),
            ],
            &[(0, joint_state(1, 0, &["a"], &[0.5], &[], &[]), 10)],
        );
        let e = McapRobotReader::new(topics())
            .read(&p)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/joint_states")
                && e.contains("/robot/joint_states (sensor_msgs/msg/JointState)")
                && e.contains("/camera/image"),
            "{e}"
        );
        // The TCP topic may be absent: TCP columns stay empty.
        let p = tmp(&dir, "notcp.mcap");
        write_mcap(
            &p,
            &[("/joint_states", JOINT_STATE, "ros2msg", "cdr")],
            &[
                (
                    0,
                    joint_state(2, 5, &["a", "b"], &[0.5, 0.6], &[1.0, 2.0], &[]),
                    10,
                ),
                // Same joints in another order: reordered by name.
                (
                    0,
                    joint_state(1, 5, &["b", "a"], &[0.7, 0.8], &[3.0, 4.0], &[]),
                    11,
                ),
            ],
        );
        let (s, r) = McapRobotReader::new(topics()).read_with_report(&p).unwrap();
        assert!(!r.tcp_topic_present);
        assert_eq!(
            s.t_dev_ns,
            [1_000_000_005, 2_000_000_005],
            "sorted by stamp"
        );
        assert_eq!(s.q_rad, [0.8, 0.7, 0.5, 0.6]);
        assert_eq!(s.qd_rad_s, [4.0, 3.0, 1.0, 2.0]);
        assert!(s.tau_nm.is_empty() && s.tcp_rotation_wxyz.is_empty());
        let mut strict = McapRobotReader::new(topics());
        strict.require_tcp = true;
        let e = strict.read(&p).unwrap_err().to_string();
        assert!(
            e.contains("/tcp_pose") && e.contains("not in the file"),
            "{e}"
        );
    }

    #[test]
    fn tf_and_foxglove_tcp_and_corrupt_cdr() {
        let dir = tempfile::tempdir().unwrap();
        let pose = [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0];
        let other = [9.0, 9.0, 9.0, 1.0, 0.0, 0.0, 0.0];
        let p = tmp(&dir, "tf.mcap");
        write_mcap(
            &p,
            &[
                ("/joint_states", JOINT_STATE, "ros2msg", "cdr"),
                ("/tf", TF_MESSAGE, "ros2msg", "cdr"),
            ],
            &[
                (0, joint_state(1, 0, &["a"], &[0.5], &[], &[]), 10),
                (1, tf(1, &[("camera", other), ("tool0", pose)]), 11),
                (1, tf(2, &[("camera", other)]), 12),
            ],
        );
        let mut r = McapRobotReader::new(McapTopics {
            joint_states: "/joint_states".into(),
            tcp_pose: "/tf".into(),
            tcp_frame: None,
        });
        let e = r.read(&p).unwrap_err().to_string();
        assert!(e.contains("tcp_frame") && e.contains("/tf"), "{e}");
        r.tcp_frame = Some("tool0".into());
        let s = r.read(&p).unwrap();
        assert_eq!(s.tcp_translation_mm, [[100.0, 200.0, 300.0]]);
        assert_eq!(s.tcp_rotation_wxyz, [[1.0, 0.0, 0.0, 0.0]]);

        // Foxglove JSON pose.
        let p = tmp(&dir, "fox.mcap");
        let json = br#"{"timestamp":{"sec":1,"nsec":0},"frame_id":"base","pose":{"position":{"x":0.1,"y":0.2,"z":0.3},"orientation":{"x":0,"y":0,"z":0,"w":-1}}}"#;
        write_mcap(
            &p,
            &[
                ("/joint_states", JOINT_STATE, "ros2msg", "cdr"),
                ("/tcp_pose", FOXGLOVE_POSE_IN_FRAME, "jsonschema", "json"),
            ],
            &[
                (0, joint_state(1, 0, &["a"], &[0.5], &[], &[]), 10),
                (1, json.to_vec(), 11),
            ],
        );
        let s = McapRobotReader::new(topics()).read(&p).unwrap();
        assert_eq!(s.tcp_rotation_wxyz, [[1.0, 0.0, 0.0, 0.0]], "first w ≥ 0");
        assert!((s.tcp_translation_mm[0][2] - 300.0).abs() < 1e-12);

        // Truncated CDR names the topic, sequence and log_time.
        let mut bad = joint_state(1, 0, &["a"], &[0.5], &[], &[]);
        bad.truncate(bad.len() - 3);
        let p = tmp(&dir, "cdr.mcap");
        write_mcap(
            &p,
            &[("/joint_states", JOINT_STATE, "ros2msg", "cdr")],
            &[(0, bad, 77)],
        );
        let e = McapRobotReader::new(topics())
            .read(&p)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/joint_states")
                && e.contains("sequence 1")
                && e.contains("log_time 77")
                && e.contains("truncated CDR"),
            "{e}"
        );
        // Big-endian CDR decodes the same as little-endian.
        let le = joint_state(3, 7, &["a"], &[0.25], &[0.5], &[0.75]);
        let mut c = Cdr::new(&le).unwrap();
        assert_eq!(c.stamp().unwrap(), 3_000_000_007);
        let mut be = vec![0u8, 0, 0, 0];
        be.extend(3u32.to_be_bytes());
        be.extend(7u32.to_be_bytes());
        be.extend(5u32.to_be_bytes());
        be.extend(b"base\0");
        be.extend([0, 0, 0]);
        be.extend(0u32.to_be_bytes());
        be.extend(1u32.to_be_bytes());
        be.extend([0, 0, 0, 0]);
        be.extend(0.25f64.to_be_bytes());
        let mut c = Cdr::new(&be).unwrap();
        assert_eq!(c.stamp().unwrap(), 3_000_000_007);
        assert_eq!(c.string().unwrap(), "base");
        assert_eq!(c.seq_len(4).unwrap(), 0);
        assert_eq!(c.seq_len(8).unwrap(), 1);
        let mut v = 0.0;
        c.f64s(1, |_, x| v = x).unwrap();
        assert_eq!(v, 0.25);
        assert!(Cdr::new(&[0, 7, 0, 0]).is_err());
        assert!(Cdr::new(&[0, 1]).is_err());
        // Arbitrary bytes never panic.
        let reader = McapRobotReader::new(topics());
        for n in 0..le.len() {
            let mut st = State::new(&reader, Path::new("x"));
            let _ = st.joint_state(&le[..n], 1, 1);
            let _ = st.tcp_sample(TcpKind::TfMessage, &le[..n], 1, 1);
            let _ = st.tcp_sample(TcpKind::PoseStamped, &le[..n], 1, 1);
            let _ = st.tcp_sample(TcpKind::TransformStamped, &le[..n], 1, 1);
            let mut flipped = le.clone();
            flipped[n] ^= 0xff;
            let _ = st.joint_state(&flipped, 1, 1);
            st.foxglove = vec![FoxgloveDecoder::Json(FoxgloveType::PoseInFrame)];
            let _ = st.tcp_sample(TcpKind::Foxglove(0), &flipped, 1, 1);
        }
        let _ = Cow::Borrowed(&le[..]);
    }

    fn sdk_fixture() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/mcap/foxglove_sdk_protobuf.mcap")
    }

    /// The Foxglove SDK's protobuf channels (three samples each) as the TCP, beside a CDR
    /// joint-state topic: each gives the same TCP samples.
    #[test]
    fn foxglove_sdk_protobuf_tcp_topics() {
        let read = |tcp_pose: &str, tcp_frame: Option<&str>| {
            McapRobotReader::new(McapTopics {
                joint_states: "/joint_states".into(),
                tcp_pose: tcp_pose.into(),
                tcp_frame: tcp_frame.map(str::to_string),
            })
            .read_with_report(&sdk_fixture())
        };
        let (pose, report) = read("/tcp_pose", None).unwrap();
        assert_eq!(report.tcp_matched, 3);
        assert_eq!(report.topics["/tf"], FOXGLOVE_FRAME_TRANSFORMS);
        assert_eq!(pose.t_dev_ns[0], 1_733_000_123_456_789);
        assert_eq!(pose.tcp_translation_mm[0], [400.0, -100.0, 300.0]);
        for (topic, frame) in [("/tcp_transform", None), ("/tf", Some("tool0"))] {
            let (s, r) = read(topic, frame).unwrap();
            assert_eq!(r.tcp_matched, 3, "{topic}");
            assert_eq!(s.t_dev_ns, pose.t_dev_ns, "{topic}");
            assert_eq!(s.tcp_translation_mm, pose.tcp_translation_mm, "{topic}");
            assert_eq!(s.tcp_rotation_wxyz, pose.tcp_rotation_wxyz, "{topic}");
        }
        // Two child frames per /tf message and no tcp_frame.
        let e = read("/tf", None).unwrap_err().to_string();
        assert!(
            e.contains("foxglove.FrameTransforms with 2 transforms") && e.contains("tcp_frame"),
            "{e}"
        );
        // A child frame that is not there: no TCP sample at all.
        let (s, r) = read("/tf", Some("camera")).unwrap();
        assert_eq!((r.tcp_samples, s.tcp_rotation_wxyz.len()), (0, 0));
    }

    /// Protobuf schema and message errors name the file, the topic and the message.
    #[test]
    fn foxglove_protobuf_errors_name_file_topic_and_message() {
        let dir = tempfile::tempdir().unwrap();
        let bytes = std::fs::read(sdk_fixture()).unwrap();
        let mut schema = Vec::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            if m.channel.topic == "/tcp_pose" {
                schema = m.channel.schema.as_ref().unwrap().data.to_vec();
                break;
            }
        }
        let write = |name: &str, schema_data: &[u8], schema_enc: &str, payload: &[u8]| {
            let p = tmp(&dir, name);
            let file = std::io::BufWriter::new(File::create(&p).unwrap());
            let mut w = mcap::WriteOptions::new().create(file).unwrap();
            let js = w.add_schema(JOINT_STATE, "ros2msg", b"").unwrap();
            let js = w
                .add_channel(js, "/joint_states", "cdr", &BTreeMap::new())
                .unwrap();
            let fox = w
                .add_schema(FOXGLOVE_POSE_IN_FRAME, schema_enc, schema_data)
                .unwrap();
            let fox = w
                .add_channel(fox, "/tcp_pose", "protobuf", &BTreeMap::new())
                .unwrap();
            for (seq, (ch, data)) in [
                (js, joint_state(1, 0, &["a"], &[0.5], &[], &[])),
                (fox, payload.to_vec()),
            ]
            .into_iter()
            .enumerate()
            {
                let h = mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: seq as u32 + 7,
                    log_time: 40 + seq as u64,
                    publish_time: 40,
                };
                w.write_to_known_channel(&h, &data).unwrap();
            }
            w.finish().unwrap();
            p
        };
        let err = |p: PathBuf| {
            McapRobotReader::new(topics())
                .read(&p)
                .unwrap_err()
                .to_string()
        };
        let e = err(write("garbage.mcap", b"\x0a\xff", "protobuf", b""));
        assert!(
            e.contains("garbage.mcap")
                && e.contains("topic /tcp_pose")
                && e.contains("not a valid google.protobuf.FileDescriptorSet"),
            "{e}"
        );
        let e = err(write("empty.mcap", b"", "protobuf", b""));
        assert!(
            e.contains("empty.mcap") && e.contains("no message \"foxglove.PoseInFrame\""),
            "{e}"
        );
        // A protobuf message under a jsonschema schema: not a combination this reader knows.
        let e = err(write("mixed.mcap", b"", "jsonschema", b""));
        assert!(e.contains("\"protobuf\"") && e.contains("/tcp_pose"), "{e}");
        let e = err(write("bad.mcap", &schema, "protobuf", b"\x0a\x05\x08"));
        assert!(
            e.contains("bad.mcap")
                && e.contains("topic /tcp_pose message sequence 8 (log_time 41)")
                && e.contains("does not decode"),
            "{e}"
        );
        let e = err(write("unset.mcap", &schema, "protobuf", b""));
        assert!(
            e.contains("log_time 41") && e.contains("foxglove.PoseInFrame.timestamp is not set"),
            "{e}"
        );
    }

    #[test]
    fn truncated_and_corrupt_mcap_files_are_errors() {
        let bytes = std::fs::read(fixture().join("robot/robot.mcap")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = tmp(&dir, "cut.mcap");
        for cut in [
            0,
            7,
            8,
            100,
            bytes.len() / 3,
            bytes.len() / 2,
            bytes.len() - 40,
            bytes.len() - 1,
        ] {
            std::fs::write(&p, &bytes[..cut]).unwrap();
            let e = McapRobotReader::new(topics())
                .read(&p)
                .unwrap_err()
                .to_string();
            assert!(e.contains("cut.mcap"), "{e}");
        }
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = McapRobotReader::new(topics())
            .read(&p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("truncated"), "{e}");
        // Flipped bytes: an error or a stream, never a panic.
        let mut rng = 0x2545F4914F6CDD1Du64;
        for _ in 0..40 {
            let mut b = bytes.clone();
            for _ in 0..4 {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                let i = (rng % b.len() as u64) as usize;
                b[i] ^= (rng >> 32) as u8 | 1;
            }
            std::fs::write(&p, &b).unwrap();
            let _ = McapRobotReader::new(topics()).read(&p);
        }
        let e = McapRobotReader::new(topics())
            .read(&tmp(&dir, "missing.mcap"))
            .unwrap_err();
        assert!(matches!(e, Error::Io { .. }));
        // The first chunk's CRC and its uncompressed size, each wrong: named errors.
        let mut at = 8;
        while bytes[at] != op::CHUNK {
            at += 9 + u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        }
        let body = at + 9;
        for (offset, why) in [(24, "CRC"), (16, "header says")] {
            let mut b = bytes.clone();
            if offset == 16 {
                // One byte more than the chunk holds.
                let size = u64::from_le_bytes(b[body + 16..body + 24].try_into().unwrap());
                b[body + 16..body + 24].copy_from_slice(&(size + 1).to_le_bytes());
            } else {
                b[body + offset] ^= 0x40;
            }
            std::fs::write(&p, &b).unwrap();
            let e = McapRobotReader::new(topics())
                .read(&p)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("cut.mcap") && e.contains("chunk") && e.contains(why),
                "{e}"
            );
        }
        let same = McapRobotReader::new(McapTopics {
            joint_states: "/x".into(),
            tcp_pose: "/x".into(),
            tcp_frame: None,
        });
        assert!(same.read(&fixture().join("robot/robot.mcap")).is_err());
    }
}
