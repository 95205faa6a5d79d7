//! Foxglove pose and transform messages in MCAP, as JSON or protobuf → poses for
//! [`mcap_robot`](crate::ingest::mcap_robot).
//!
//! | Schema | Fields read |
//! |---|---|
//! | `foxglove.PoseInFrame` | `timestamp`, `pose.position.{x,y,z}`, `pose.orientation.{x,y,z,w}` |
//! | `foxglove.FrameTransform` | `timestamp`, `child_frame_id`, `translation.{x,y,z}`, `rotation.{x,y,z,w}` |
//! | `foxglove.FrameTransforms` | `transforms`: a list of `foxglove.FrameTransform` |
//!
//! **JSON** (message encoding `json`): the timestamp is `{"sec", "nsec"}`, as Foxglove writes
//! it; every field listed is required.
//!
//! **Protobuf** (message and schema encoding `protobuf`, what the Foxglove SDK's typed
//! channels write): the schema data is a serialized `google.protobuf.FileDescriptorSet`. It is
//! parsed once per channel with `prost-reflect` (on top of the well-known types, so a set
//! that leaves out `google/protobuf/timestamp.proto` still resolves), the schema name is
//! looked up in it, and the fields above are checked there by name and type before any
//! message is read, so any writer's descriptor works whatever its field numbers. Messages
//! are then decoded dynamically and read by field name. The timestamp is a
//! `google.protobuf.Timestamp` (`seconds`, `nanos`). Message fields (`timestamp`, `pose`,
//! `position`, …) must be set; scalars follow protobuf's rule that an absent scalar is zero.

use std::borrow::Cow;

use prost_reflect::prost::Message as _;
use prost_reflect::prost_types::FileDescriptorSet;
use prost_reflect::{
    DescriptorPool, DynamicMessage, FieldDescriptor, Kind, MessageDescriptor, ReflectMessage, Value,
};
use serde::Deserialize;

/// Foxglove pose schema.
pub const FOXGLOVE_POSE_IN_FRAME: &str = "foxglove.PoseInFrame";
/// Foxglove single-transform schema.
pub const FOXGLOVE_FRAME_TRANSFORM: &str = "foxglove.FrameTransform";
/// Foxglove transform-list schema.
pub const FOXGLOVE_FRAME_TRANSFORMS: &str = "foxglove.FrameTransforms";

/// The Foxglove schemas this reader decodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum FoxgloveType {
    /// `foxglove.PoseInFrame`: one pose, no child frame.
    PoseInFrame,
    /// `foxglove.FrameTransform`: one transform.
    FrameTransform,
    /// `foxglove.FrameTransforms`: a list of transforms.
    FrameTransforms,
}

impl FoxgloveType {
    /// The type of a schema name, if it is one this reader decodes.
    pub(crate) fn from_schema_name(name: &str) -> Option<Self> {
        match name {
            FOXGLOVE_POSE_IN_FRAME => Some(FoxgloveType::PoseInFrame),
            FOXGLOVE_FRAME_TRANSFORM => Some(FoxgloveType::FrameTransform),
            FOXGLOVE_FRAME_TRANSFORMS => Some(FoxgloveType::FrameTransforms),
            _ => None,
        }
    }

    /// The schema name.
    pub(crate) fn name(self) -> &'static str {
        match self {
            FoxgloveType::PoseInFrame => FOXGLOVE_POSE_IN_FRAME,
            FoxgloveType::FrameTransform => FOXGLOVE_FRAME_TRANSFORM,
            FoxgloveType::FrameTransforms => FOXGLOVE_FRAME_TRANSFORMS,
        }
    }

    /// Whether a message carries child frames (and so may need `tcp_frame` to choose).
    pub(crate) fn has_child_frames(self) -> bool {
        !matches!(self, FoxgloveType::PoseInFrame)
    }
}

/// One pose of a message: stamp in ns, the child frame (transforms only) and
/// `[px, py, pz, qx, qy, qz, qw]` in metres.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct FoxglovePose {
    pub(crate) stamp_ns: i64,
    pub(crate) child_frame_id: Option<String>,
    pub(crate) pose: [f64; 7],
}

/// How a channel's messages are decoded.
#[derive(Debug, Clone)]
pub(crate) enum FoxgloveDecoder {
    /// Message encoding `json`.
    Json(FoxgloveType),
    /// Message encoding `protobuf`, with the schema's descriptor of `ty`.
    Protobuf {
        ty: FoxgloveType,
        message: MessageDescriptor,
    },
}

impl FoxgloveDecoder {
    /// A protobuf decoder of `ty` from the schema data (a serialized `FileDescriptorSet`),
    /// its fields checked against what the decoder reads. The error says what is wrong with
    /// the schema; the caller adds the file and the topic.
    pub(crate) fn protobuf(
        ty: FoxgloveType,
        schema_data: &[u8],
    ) -> std::result::Result<Self, String> {
        let invalid = |e: &dyn std::fmt::Display| {
            format!(
                "the protobuf schema {:?} ({} bytes) is not a valid \
                 google.protobuf.FileDescriptorSet: {e}",
                ty.name(),
                schema_data.len()
            )
        };
        let mut set = FileDescriptorSet::decode(schema_data).map_err(|e| invalid(&e))?;
        // prost-reflect 0.16 panics (an index past its file list) on a `syntax` it does not
        // know, found by fuzzing: checked here first. Empty means proto2, as when unset.
        for f in &mut set.file {
            match f.syntax.as_deref() {
                None | Some("proto2" | "proto3") => {}
                Some("") => f.syntax = None,
                Some(other) => {
                    return Err(invalid(&format_args!(
                        "file {:?} has syntax {other:?}; this reader knows proto2 and proto3",
                        f.name()
                    )));
                }
            }
        }
        let mut pool = DescriptorPool::global();
        pool.add_file_descriptor_set(set).map_err(|e| invalid(&e))?;
        let message = pool.get_message_by_name(ty.name()).ok_or_else(|| {
            let mut names: Vec<String> = pool
                .all_messages()
                .map(|m| m.full_name().to_string())
                .filter(|n| !n.starts_with("google.protobuf."))
                .collect();
            names.sort();
            format!(
                "the schema's FileDescriptorSet has no message {:?} (it defines {})",
                ty.name(),
                if names.is_empty() {
                    "none besides google.protobuf's".to_string()
                } else {
                    names.join(", ")
                }
            )
        })?;
        let layout = match ty {
            FoxgloveType::PoseInFrame => &POSE_IN_FRAME,
            FoxgloveType::FrameTransform => &FRAME_TRANSFORM,
            FoxgloveType::FrameTransforms => &FRAME_TRANSFORMS,
        };
        check_layout(&message, layout, ty.name())?;
        Ok(FoxgloveDecoder::Protobuf { ty, message })
    }

    /// The schema this decoder reads.
    pub(crate) fn ty(&self) -> FoxgloveType {
        match self {
            FoxgloveDecoder::Json(ty) | FoxgloveDecoder::Protobuf { ty, .. } => *ty,
        }
    }

    /// Decodes one message into `out` (cleared first).
    pub(crate) fn decode(
        &self,
        data: &[u8],
        out: &mut Vec<FoxglovePose>,
    ) -> std::result::Result<(), String> {
        out.clear();
        match self {
            FoxgloveDecoder::Json(ty) => decode_json(*ty, data, out),
            FoxgloveDecoder::Protobuf { ty, message } => {
                let m = DynamicMessage::decode(message.clone(), data).map_err(|e| {
                    format!("the protobuf {} message does not decode: {e}", ty.name())
                })?;
                let at = Path(ty.name());
                match ty {
                    FoxgloveType::PoseInFrame => {
                        let stamp_ns = proto_stamp(&m, at)?;
                        let pose = sub(&m, "pose", at)?;
                        let pose_at = at.join("pose");
                        let pat = Path(&pose_at);
                        let p = vec3(&*sub(&pose, "position", pat)?, pat.join("position"))?;
                        let o = quat(&*sub(&pose, "orientation", pat)?, pat.join("orientation"))?;
                        out.push(FoxglovePose {
                            stamp_ns,
                            child_frame_id: None,
                            pose: [p[0], p[1], p[2], o[0], o[1], o[2], o[3]],
                        });
                    }
                    FoxgloveType::FrameTransform => out.push(proto_transform(&m, at)?),
                    FoxgloveType::FrameTransforms => {
                        let list = field(&m, "transforms", at)?;
                        let Value::List(items) = list.as_ref() else {
                            return Err(format!("{} is not a list", at.join("transforms")));
                        };
                        for (i, item) in items.iter().enumerate() {
                            let at = format!("{}[{i}]", at.join("transforms"));
                            let Value::Message(t) = item else {
                                return Err(format!("{at} is not a message"));
                            };
                            out.push(proto_transform(t, Path(&at))?);
                        }
                    }
                }
                Ok(())
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// Protobuf: the fields read, checked once against the writer's descriptor.

/// A field the decoder reads and the type it must have.
enum Want {
    /// `double` or `float`.
    Float,
    /// Any integer type.
    Int,
    /// `string`.
    Str,
    /// A singular message with these fields.
    Msg(&'static [(&'static str, Want)]),
    /// A repeated message with these fields.
    List(&'static [(&'static str, Want)]),
}

const VEC3: Want = Want::Msg(&[("x", Want::Float), ("y", Want::Float), ("z", Want::Float)]);
const QUAT: Want = Want::Msg(&[
    ("x", Want::Float),
    ("y", Want::Float),
    ("z", Want::Float),
    ("w", Want::Float),
]);
const TIMESTAMP: Want = Want::Msg(&[("seconds", Want::Int), ("nanos", Want::Int)]);
const TRANSFORM_FIELDS: &[(&str, Want)] = &[
    ("timestamp", TIMESTAMP),
    ("child_frame_id", Want::Str),
    ("translation", VEC3),
    ("rotation", QUAT),
];
const POSE_IN_FRAME: Want = Want::Msg(&[
    ("timestamp", TIMESTAMP),
    (
        "pose",
        Want::Msg(&[("position", VEC3), ("orientation", QUAT)]),
    ),
]);
const FRAME_TRANSFORM: Want = Want::Msg(TRANSFORM_FIELDS);
const FRAME_TRANSFORMS: Want = Want::Msg(&[("transforms", Want::List(TRANSFORM_FIELDS))]);

/// Checks that `message` has the fields of `want` by name, with compatible types.
fn check_layout(
    message: &MessageDescriptor,
    want: &Want,
    at: &str,
) -> std::result::Result<(), String> {
    let (Want::Msg(fields) | Want::List(fields)) = want else {
        return Ok(());
    };
    for (name, w) in *fields {
        let here = format!("{at}.{name}");
        let Some(f) = message.get_field_by_name(name) else {
            return Err(format!(
                "message {} in the schema has no field {name:?} (needed for {here})",
                message.full_name()
            ));
        };
        let kind = f.kind();
        let ok = match (w, &kind) {
            (Want::Float, Kind::Double | Kind::Float) => !f.is_list(),
            (Want::Int, k) => {
                !f.is_list()
                    && matches!(
                        k,
                        Kind::Int32
                            | Kind::Int64
                            | Kind::Uint32
                            | Kind::Uint64
                            | Kind::Sint32
                            | Kind::Sint64
                            | Kind::Fixed32
                            | Kind::Fixed64
                            | Kind::Sfixed32
                            | Kind::Sfixed64
                    )
            }
            (Want::Str, Kind::String) => !f.is_list(),
            (Want::Msg(_), Kind::Message(_)) => !f.is_list() && !f.is_map(),
            (Want::List(_), Kind::Message(_)) => f.is_list(),
            _ => false,
        };
        if !ok {
            let expected = match w {
                Want::Float => "double or float",
                Want::Int => "an integer",
                Want::Str => "string",
                Want::Msg(_) => "a message",
                Want::List(_) => "a repeated message",
            };
            return Err(format!(
                "field {here} is {}{kind:?} in the schema, expected {expected}",
                if f.is_list() { "repeated " } else { "" }
            ));
        }
        if let Kind::Message(m) = kind {
            check_layout(&m, w, &here)?;
        }
    }
    Ok(())
}

/// A dotted field path for error messages.
#[derive(Clone, Copy)]
struct Path<'a>(&'a str);

impl Path<'_> {
    fn join(self, name: &str) -> String {
        format!("{}.{name}", self.0)
    }
}

impl std::fmt::Display for Path<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

fn descriptor_field(
    m: &DynamicMessage,
    name: &str,
    at: Path<'_>,
) -> std::result::Result<FieldDescriptor, String> {
    m.descriptor()
        .get_field_by_name(name)
        .ok_or_else(|| format!("{} has no field {name:?}", at))
}

/// A field's value (its default when unset).
fn field<'m>(
    m: &'m DynamicMessage,
    name: &str,
    at: Path<'_>,
) -> std::result::Result<Cow<'m, Value>, String> {
    let f = descriptor_field(m, name, at)?;
    Ok(m.get_field(&f))
}

/// A message field, which must be set.
fn sub<'m>(
    m: &'m DynamicMessage,
    name: &str,
    at: Path<'_>,
) -> std::result::Result<Cow<'m, DynamicMessage>, String> {
    let f = descriptor_field(m, name, at)?;
    if !m.has_field(&f) {
        return Err(format!("{} is not set", at.join(name)));
    }
    match m.get_field(&f) {
        Cow::Borrowed(Value::Message(v)) => Ok(Cow::Borrowed(v)),
        Cow::Owned(Value::Message(v)) => Ok(Cow::Owned(v)),
        _ => Err(format!("{} is not a message", at.join(name))),
    }
}

fn float(m: &DynamicMessage, name: &str, at: &str) -> std::result::Result<f64, String> {
    match field(m, name, Path(at))?.as_ref() {
        Value::F64(v) => Ok(*v),
        Value::F32(v) => Ok(f64::from(*v)),
        v => Err(format!("{at}.{name} is {v:?}, not a float")),
    }
}

fn int(m: &DynamicMessage, name: &str, at: &str) -> std::result::Result<i64, String> {
    match field(m, name, Path(at))?.as_ref() {
        Value::I32(v) => Ok(i64::from(*v)),
        Value::I64(v) => Ok(*v),
        Value::U32(v) => Ok(i64::from(*v)),
        Value::U64(v) => {
            i64::try_from(*v).map_err(|_| format!("{at}.{name} = {v} does not fit in i64"))
        }
        v => Err(format!("{at}.{name} is {v:?}, not an integer")),
    }
}

fn vec3(m: &DynamicMessage, at: String) -> std::result::Result<[f64; 3], String> {
    Ok([
        float(m, "x", &at)?,
        float(m, "y", &at)?,
        float(m, "z", &at)?,
    ])
}

/// `[x, y, z, w]`.
fn quat(m: &DynamicMessage, at: String) -> std::result::Result<[f64; 4], String> {
    Ok([
        float(m, "x", &at)?,
        float(m, "y", &at)?,
        float(m, "z", &at)?,
        float(m, "w", &at)?,
    ])
}

/// The message's `timestamp` (a `google.protobuf.Timestamp`) in ns.
fn proto_stamp(m: &DynamicMessage, at: Path<'_>) -> std::result::Result<i64, String> {
    let t = sub(m, "timestamp", at)?;
    let here = at.join("timestamp");
    let seconds = int(&t, "seconds", &here)?;
    let nanos = int(&t, "nanos", &here)?;
    let nanos = u32::try_from(nanos)
        .map_err(|_| format!("{here}.nanos = {nanos} is negative (must be 0..1e9)"))?;
    super::mcap_robot::time_ns(seconds, nanos).map_err(|e| format!("{here}: {e}"))
}

fn proto_transform(m: &DynamicMessage, at: Path<'_>) -> std::result::Result<FoxglovePose, String> {
    let stamp_ns = proto_stamp(m, at)?;
    let child = match field(m, "child_frame_id", at)?.as_ref() {
        Value::String(s) => s.clone(),
        v => {
            return Err(format!(
                "{} is {v:?}, not a string",
                at.join("child_frame_id")
            ));
        }
    };
    let p = vec3(&*sub(m, "translation", at)?, at.join("translation"))?;
    let o = quat(&*sub(m, "rotation", at)?, at.join("rotation"))?;
    Ok(FoxglovePose {
        stamp_ns,
        child_frame_id: Some(child),
        pose: [p[0], p[1], p[2], o[0], o[1], o[2], o[3]],
    })
}

// ---------------------------------------------------------------------------------------
// JSON.

#[derive(Deserialize)]
struct JsonTime {
    sec: i64,
    nsec: u32,
}

#[derive(Deserialize)]
struct JsonVec3 {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Deserialize)]
struct JsonQuat {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Deserialize)]
struct JsonPose {
    position: JsonVec3,
    orientation: JsonQuat,
}

#[derive(Deserialize)]
struct JsonPoseInFrame {
    timestamp: JsonTime,
    pose: JsonPose,
}

#[derive(Deserialize)]
struct JsonFrameTransform {
    timestamp: JsonTime,
    child_frame_id: String,
    translation: JsonVec3,
    rotation: JsonQuat,
}

#[derive(Deserialize)]
struct JsonFrameTransforms {
    transforms: Vec<JsonFrameTransform>,
}

fn json_pose(
    t: &JsonTime,
    child: Option<String>,
    p: &JsonVec3,
    o: &JsonQuat,
) -> std::result::Result<FoxglovePose, String> {
    Ok(FoxglovePose {
        stamp_ns: super::mcap_robot::time_ns(t.sec, t.nsec)?,
        child_frame_id: child,
        pose: [p.x, p.y, p.z, o.x, o.y, o.z, o.w],
    })
}

fn json_transform(t: JsonFrameTransform) -> std::result::Result<FoxglovePose, String> {
    json_pose(
        &t.timestamp,
        Some(t.child_frame_id),
        &t.translation,
        &t.rotation,
    )
}

fn decode_json(
    ty: FoxgloveType,
    data: &[u8],
    out: &mut Vec<FoxglovePose>,
) -> std::result::Result<(), String> {
    let invalid = |e: serde_json::Error| format!("invalid {} JSON: {e}", ty.name());
    match ty {
        FoxgloveType::PoseInFrame => {
            let m: JsonPoseInFrame = serde_json::from_slice(data).map_err(invalid)?;
            out.push(json_pose(
                &m.timestamp,
                None,
                &m.pose.position,
                &m.pose.orientation,
            )?);
        }
        FoxgloveType::FrameTransform => {
            let m: JsonFrameTransform = serde_json::from_slice(data).map_err(invalid)?;
            out.push(json_transform(m)?);
        }
        FoxgloveType::FrameTransforms => {
            let m: JsonFrameTransforms = serde_json::from_slice(data).map_err(invalid)?;
            for t in m.transforms {
                out.push(json_transform(t)?);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// An MCAP written by the Foxglove SDK (Python `foxglove-sdk` 0.30.3, its default
    /// protobuf channels; `tests/data/SOURCES.md`), three samples per topic.
    fn sdk_mcap() -> Vec<u8> {
        std::fs::read(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/data/mcap/foxglove_sdk_protobuf.mcap"),
        )
        .unwrap()
    }

    /// A channel's schema name, schema data and message payloads, in file order.
    type SdkChannel = (String, Vec<u8>, Vec<Vec<u8>>);

    /// The protobuf channels of [`sdk_mcap`] by topic.
    fn sdk_channels() -> BTreeMap<String, SdkChannel> {
        let bytes = sdk_mcap();
        let mut out = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let Some(s) = m.channel.schema.as_ref() else {
                continue;
            };
            if s.encoding != "protobuf" {
                continue;
            }
            assert_eq!(m.channel.message_encoding, "protobuf");
            out.entry(m.channel.topic.clone())
                .or_insert_with(|| (s.name.clone(), s.data.to_vec(), Vec::new()))
                .2
                .push(m.data.to_vec());
        }
        out
    }

    /// What `tests/python/write_foxglove_mcap.py` wrote for sample `k`: stamp and the TCP
    /// `[px, py, pz, qx, qy, qz, qw]`.
    fn written(k: usize) -> (i64, [f64; 7]) {
        let t = 1_733_000_123_456_789 + k as i64 * 2_000_000;
        let s = k as f64 / 500.0;
        let half = 0.5 * (0.4 + 0.2 * (0.5 * s).sin());
        let n = (0.2f64 * 0.2 + 0.5 * 0.5 + 0.84 * 0.84).sqrt();
        let axis = [0.2 / n, -0.5 / n, 0.84 / n];
        let sh = half.sin();
        (
            t,
            [
                0.40 + 0.05 * s.sin(),
                -0.10 + 0.02 * s,
                0.30,
                sh * axis[0],
                sh * axis[1],
                sh * axis[2],
                half.cos(),
            ],
        )
    }

    fn close(a: &[f64; 7], b: &[f64; 7]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-15)
    }

    #[test]
    fn reads_the_sdk_protobuf_channels_by_field_name() {
        let ch = sdk_channels();
        assert_eq!(
            ch.keys().collect::<Vec<_>>(),
            ["/tcp_pose", "/tcp_transform", "/tf"]
        );
        let mut poses = Vec::new();
        for (topic, (schema, data, msgs)) in &ch {
            let ty = FoxgloveType::from_schema_name(schema).unwrap();
            let dec = FoxgloveDecoder::protobuf(ty, data).unwrap();
            assert_eq!(msgs.len(), 3, "{topic}");
            for (k, m) in msgs.iter().enumerate() {
                dec.decode(m, &mut poses).unwrap();
                let (t, v) = written(k);
                let tool = poses.last().unwrap();
                assert_eq!(tool.stamp_ns, t, "{topic} {k}");
                assert!(close(&tool.pose, &v), "{topic} {k}: {tool:?} vs {v:?}");
                match ty {
                    FoxgloveType::PoseInFrame => {
                        assert_eq!(poses.len(), 1);
                        assert_eq!(tool.child_frame_id, None);
                    }
                    FoxgloveType::FrameTransform => {
                        assert_eq!(poses.len(), 1);
                        assert_eq!(tool.child_frame_id.as_deref(), Some("tool0"));
                    }
                    FoxgloveType::FrameTransforms => {
                        assert_eq!(poses.len(), 2);
                        assert_eq!(poses[0].child_frame_id.as_deref(), Some("base"));
                        assert_eq!(poses[0].pose, [1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
                        assert_eq!(tool.child_frame_id.as_deref(), Some("tool0"));
                    }
                }
            }
        }
    }

    #[test]
    fn json_and_protobuf_give_the_same_poses() {
        let ch = sdk_channels();
        let mut from_proto = Vec::new();
        let mut from_json = Vec::new();
        let (schema, data, msgs) = &ch["/tcp_transform"];
        let dec = FoxgloveDecoder::protobuf(FoxgloveType::from_schema_name(schema).unwrap(), data)
            .unwrap();
        dec.decode(&msgs[1], &mut from_proto).unwrap();
        let (t, v) = written(1);
        let json = format!(
            r#"{{"timestamp":{{"sec":{},"nsec":{}}},"parent_frame_id":"base","child_frame_id":"tool0","translation":{{"x":{:?},"y":{:?},"z":{:?}}},"rotation":{{"x":{:?},"y":{:?},"z":{:?},"w":{:?}}}}}"#,
            t / 1_000_000_000,
            t % 1_000_000_000,
            v[0],
            v[1],
            v[2],
            v[3],
            v[4],
            v[5],
            v[6]
        );
        FoxgloveDecoder::Json(FoxgloveType::FrameTransform)
            .decode(json.as_bytes(), &mut from_json)
            .unwrap();
        assert_eq!(from_json[0].stamp_ns, from_proto[0].stamp_ns);
        assert_eq!(from_json[0].child_frame_id, from_proto[0].child_frame_id);
        assert!(close(&from_json[0].pose, &from_proto[0].pose));
        let list = format!(r#"{{"transforms":[{json},{json}]}}"#);
        FoxgloveDecoder::Json(FoxgloveType::FrameTransforms)
            .decode(list.as_bytes(), &mut from_json)
            .unwrap();
        assert_eq!(from_json.len(), 2);
        let e = FoxgloveDecoder::Json(FoxgloveType::FrameTransform)
            .decode(br#"{"timestamp":{"sec":1,"nsec":0}}"#, &mut from_json)
            .unwrap_err();
        assert!(e.contains("foxglove.FrameTransform JSON"), "{e}");
    }

    /// The SDK's descriptor set of `topic`, edited by `edit`, re-encoded.
    fn edited(topic: &str, edit: impl FnOnce(&mut FileDescriptorSet)) -> Vec<u8> {
        let ch = sdk_channels();
        let mut set = FileDescriptorSet::decode(ch[topic].1.as_slice()).unwrap();
        edit(&mut set);
        set.encode_to_vec()
    }

    fn message_mut<'a>(
        set: &'a mut FileDescriptorSet,
        name: &str,
    ) -> &'a mut prost_reflect::prost_types::DescriptorProto {
        set.file
            .iter_mut()
            .flat_map(|f| f.message_type.iter_mut())
            .find(|m| m.name() == name)
            .unwrap()
    }

    #[test]
    fn schema_errors_say_what_is_wrong() {
        let pose = FoxgloveType::PoseInFrame;
        // Not a FileDescriptorSet at all.
        let e = FoxgloveDecoder::protobuf(pose, b"\xff\xff\xff").unwrap_err();
        assert!(
            e.contains("not a valid google.protobuf.FileDescriptorSet") && e.contains("3 bytes"),
            "{e}"
        );
        // A real set that lacks the schema's message names what it defines.
        let ch = sdk_channels();
        let e = FoxgloveDecoder::protobuf(pose, &ch["/tcp_transform"].1).unwrap_err();
        assert!(
            e.contains("no message \"foxglove.PoseInFrame\"")
                && e.contains("foxglove.FrameTransform, foxglove.Quaternion"),
            "{e}"
        );
        let e = FoxgloveDecoder::protobuf(pose, b"").unwrap_err();
        assert!(e.contains("none besides"), "{e}");
        // A field renamed: named with its path.
        let data = edited("/tcp_pose", |set| {
            let q = message_mut(set, "Quaternion");
            q.field.iter_mut().find(|f| f.name() == "w").unwrap().name = Some("ww".into());
        });
        let e = FoxgloveDecoder::protobuf(pose, &data).unwrap_err();
        assert!(
            e.contains("foxglove.Quaternion")
                && e.contains("foxglove.PoseInFrame.pose.orientation.w"),
            "{e}"
        );
        // A field of another type.
        let data = edited("/tcp_pose", |set| {
            let v = message_mut(set, "Vector3");
            let x = v.field.iter_mut().find(|f| f.name() == "x").unwrap();
            x.set_type(prost_reflect::prost_types::field_descriptor_proto::Type::String);
        });
        let e = FoxgloveDecoder::protobuf(pose, &data).unwrap_err();
        assert!(
            e.contains("foxglove.PoseInFrame.pose.position.x is string") && e.contains("double"),
            "{e}"
        );
        // A syntax prost-reflect does not know (it panicked on one): a named error.
        for (syntax, ok) in [("prouo3", false), ("editions", false), ("", true)] {
            let data = edited("/tcp_pose", |set| {
                set.file.last_mut().unwrap().syntax = Some(syntax.into());
            });
            match FoxgloveDecoder::protobuf(pose, &data) {
                Ok(_) => assert!(ok, "{syntax:?}"),
                Err(e) => assert!(
                    !ok && e.contains(&format!(
                        "\"foxglove/PoseInFrame.proto\" has syntax {syntax:?}"
                    )),
                    "{e}"
                ),
            }
        }
        // A missing dependency file resolves from the well-known types.
        let data = edited("/tcp_pose", |set| {
            set.file
                .retain(|f| f.name() != "google/protobuf/timestamp.proto");
        });
        FoxgloveDecoder::protobuf(pose, &data).unwrap();
    }

    #[test]
    fn fields_are_found_by_name_not_number() {
        // Every field number of the SDK's descriptors shifted by 10: a message encoded with
        // those numbers decodes to the same pose.
        let data = edited("/tcp_pose", |set| {
            for f in set.file.iter_mut().flat_map(|f| f.message_type.iter_mut()) {
                for fd in &mut f.field {
                    fd.number = Some(fd.number() + 10);
                }
            }
        });
        let dec = FoxgloveDecoder::protobuf(FoxgloveType::PoseInFrame, &data).unwrap();
        let FoxgloveDecoder::Protobuf { message, .. } = &dec else {
            unreachable!()
        };
        let orig = sdk_channels();
        let (_, sdk_data, msgs) = &orig["/tcp_pose"];
        let sdk = FoxgloveDecoder::protobuf(FoxgloveType::PoseInFrame, sdk_data).unwrap();
        let FoxgloveDecoder::Protobuf {
            message: sdk_desc, ..
        } = &sdk
        else {
            unreachable!()
        };
        // Re-encode the SDK's message under the shifted numbers, field by field by name.
        fn renumber(m: &DynamicMessage, to: MessageDescriptor) -> DynamicMessage {
            let mut out = DynamicMessage::new(to.clone());
            for (f, v) in m.fields() {
                let v = match v {
                    Value::Message(sub) => {
                        let Kind::Message(d) = to.get_field_by_name(f.name()).unwrap().kind()
                        else {
                            unreachable!()
                        };
                        Value::Message(renumber(sub, d))
                    }
                    v => v.clone(),
                };
                out.set_field_by_name(f.name(), v);
            }
            out
        }
        let m = DynamicMessage::decode(sdk_desc.clone(), msgs[2].as_slice()).unwrap();
        let bytes = renumber(&m, message.clone()).encode_to_vec();
        assert_ne!(bytes, msgs[2], "the numbers really differ");
        let (mut a, mut b) = (Vec::new(), Vec::new());
        dec.decode(&bytes, &mut a).unwrap();
        sdk.decode(&msgs[2], &mut b).unwrap();
        assert_eq!(a, b);
        assert_eq!(a[0].stamp_ns, written(2).0);
    }

    #[test]
    fn message_errors_say_what_is_wrong() {
        let ch = sdk_channels();
        let (_, data, msgs) = &ch["/tf"];
        let dec = FoxgloveDecoder::protobuf(FoxgloveType::FrameTransforms, data).unwrap();
        let mut out = Vec::new();
        let m = &msgs[0];
        let e = dec.decode(&m[..m.len() - 3], &mut out).unwrap_err();
        assert!(
            e.contains("protobuf foxglove.FrameTransforms message does not decode"),
            "{e}"
        );
        // An empty message is valid protobuf: no transforms.
        dec.decode(b"", &mut out).unwrap();
        assert!(out.is_empty());
        // A transform whose message fields are unset.
        let (_, data, _) = &ch["/tcp_pose"];
        let pose = FoxgloveDecoder::protobuf(FoxgloveType::PoseInFrame, data).unwrap();
        let e = pose.decode(b"", &mut out).unwrap_err();
        assert_eq!(e, "foxglove.PoseInFrame.timestamp is not set");
        let FoxgloveDecoder::Protobuf { message, .. } = &pose else {
            unreachable!()
        };
        let mut m =
            DynamicMessage::decode(message.clone(), ch["/tcp_pose"].2[0].as_slice()).unwrap();
        let Some(Value::Message(p)) = m.get_field_by_name_mut("pose") else {
            unreachable!()
        };
        p.clear_field_by_name("orientation");
        let e = pose.decode(&m.encode_to_vec(), &mut out).unwrap_err();
        assert_eq!(e, "foxglove.PoseInFrame.pose.orientation is not set");
        let Some(Value::Message(t)) = m.get_field_by_name_mut("timestamp") else {
            unreachable!()
        };
        t.set_field_by_name("nanos", Value::I32(-1));
        let e = pose.decode(&m.encode_to_vec(), &mut out).unwrap_err();
        assert!(e.contains("timestamp.nanos = -1 is negative"), "{e}");
        // Arbitrary bytes never panic.
        for msg in &ch["/tf"].2 {
            for n in 0..msg.len() {
                let _ = dec.decode(&msg[..n], &mut out);
                let mut flipped = msg.clone();
                flipped[n] ^= 0xa5;
                let _ = dec.decode(&flipped, &mut out);
            }
        }
    }
}
