//! The token shard families: `pit` (one row per case: the PIT text and its images as PNG bytes
//! with their geometry), `tast` (one row per grid step) and `agt` (one row per issued action
//! with its parsed fields and safety mask). `docs/shards.md` lists every column.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BinaryArray, Float64Array, Int32Array, Int64Array, RecordBatch, StringArray,
};
use arrow_schema::SchemaRef;

use super::parquet::ShardMeta;
use super::schema::{FieldSpec, FieldType, ShardSchema};
use crate::align::timeline::Timeline;
use crate::error::{Error, Result};
use crate::tokenize::run::CaseTokens;

/// Schema version of the `pit` family.
pub const PIT_SCHEMA_VERSION: u32 = 1;
/// Schema version of the `tast` family.
pub const TAST_SCHEMA_VERSION: u32 = 1;
/// Schema version of the `agt` family.
pub const AGT_SCHEMA_VERSION: u32 = 1;

pub(super) fn f(
    name: &str,
    t: FieldType,
    nullable: bool,
    unit: Option<&str>,
    meaning: &str,
) -> FieldSpec {
    FieldSpec {
        name: name.into(),
        data_type: t,
        nullable,
        unit: unit.map(str::to_string),
        meaning: meaning.into(),
    }
}

pub(super) fn family(name: &str, version: u32, fields: Vec<FieldSpec>) -> ShardSchema {
    ShardSchema {
        family: name.into(),
        version,
        parameters: BTreeMap::new(),
        fields,
        metadata_keys: vec![
            super::parquet::KEY_SCHEMA_VERSION.into(),
            super::parquet::KEY_SHARD.into(),
            super::parquet::KEY_REGISTRY_HASH.into(),
            super::parquet::KEY_VERSION.into(),
            super::parquet::KEY_CASE_ID.into(),
        ],
    }
}

/// The `pit` family: one row per image of the case's PIT block (the text repeated on the
/// first row only would break columnar readers, so every row carries the case id and the
/// block text is in row 0's `text` and null elsewhere).
pub fn pit_spec() -> ShardSchema {
    use FieldType::*;
    family(
        "pit",
        PIT_SCHEMA_VERSION,
        vec![
            f("case_id", Utf8, false, None, "pseudonymous case id"),
            f(
                "image_index",
                Int32,
                false,
                None,
                "position of the image in the PIT block's image order (MIPs, then key views plane by plane)",
            ),
            f("kind", Utf8, false, None, "mip or key_view"),
            f(
                "view",
                Utf8,
                true,
                None,
                "ap or lateral for a MIP; null for a key view",
            ),
            f(
                "plane",
                Utf8,
                true,
                None,
                "plane id of a key view; null for a MIP",
            ),
            f(
                "offset_mm",
                Float64,
                true,
                Some("mm"),
                "key view offset along the plane normal; null for a MIP",
            ),
            f("width", Int32, false, Some("px"), "image columns"),
            f("height", Int32, false, Some("px"), "image rows"),
            f("spacing_mm", Float64, false, Some("mm"), "pixel pitch"),
            f(
                "origin_lps_mm",
                Float64List(super::schema::ListLen::Fixed(3)),
                true,
                Some("mm"),
                "key view: LPS centre of pixel (0, 0); null for a MIP",
            ),
            f(
                "u_lps",
                Float64List(super::schema::ListLen::Fixed(3)),
                false,
                None,
                "LPS direction of increasing column (key view: the cut direction; MIP: image right)",
            ),
            f(
                "v_lps",
                Float64List(super::schema::ListLen::Fixed(3)),
                false,
                None,
                "LPS direction of increasing row (key view: n × u; MIP: image down)",
            ),
            f("png", Binary, false, None, "8-bit grayscale PNG"),
            f("text", Utf8, true, None, "the PIT token block (row 0 only)"),
            f(
                "tokens",
                Int32,
                true,
                None,
                "tokens in the PIT block (row 0 only)",
            ),
        ],
    )
}

/// The `tast` family: one row per grid step.
pub fn tast_spec() -> ShardSchema {
    use FieldType::*;
    family(
        "tast",
        TAST_SCHEMA_VERSION,
        vec![
            f(
                "step",
                Int64,
                false,
                None,
                "grid step, 0-based (joins the timeline shard)",
            ),
            f(
                "t_ns",
                Int64,
                false,
                Some("ns"),
                "grid time on the reference clock",
            ),
            f("tokens", Int32, false, None, "tokens in the block"),
            f(
                "rgbd_frame",
                Int32,
                true,
                None,
                "RGB-D frame index the <RGBD> group refers to; null for <RGBD><NA>",
            ),
            f("text", Utf8, false, None, "the TAST token block"),
        ],
    )
}

/// The `agt` family: one row per issued motion command.
pub fn agt_spec() -> ShardSchema {
    use FieldType::*;
    family(
        "agt",
        AGT_SCHEMA_VERSION,
        vec![
            f(
                "action_index",
                Int32,
                false,
                None,
                "order of the action in the case",
            ),
            f(
                "step",
                Int64,
                false,
                None,
                "grid step the command is placed on",
            ),
            f(
                "t_ns",
                Int64,
                false,
                Some("ns"),
                "console time of the command, reference clock",
            ),
            f(
                "console_line",
                Int64,
                false,
                None,
                "line of the command in the console log",
            ),
            f("primitive", Utf8, false, None, "MOVE, ALIGN or CUT"),
            f(
                "bone",
                Utf8,
                true,
                None,
                "target frame of a MOVE (femur, tibia)",
            ),
            f("plane", Utf8, true, None, "plane of an ALIGN or CUT"),
            f(
                "text",
                Utf8,
                true,
                None,
                "the action tokens; null when a parameter is outside the registry",
            ),
            f(
                "target_rel_mm",
                Float64List(super::schema::ListLen::Fixed(3)),
                true,
                Some("mm"),
                "decoded target (bin centre) relative to the knee centre; null for a CUT",
            ),
            f(
                "depth_mm",
                Float64,
                true,
                Some("mm"),
                "decoded CUT depth (bin centre)",
            ),
            f(
                "quantization_error_mm",
                Float64,
                true,
                Some("mm"),
                "largest |decoded − commanded| over the parameters",
            ),
            f(
                "grammar_root",
                Utf8,
                false,
                None,
                "grammar start rule of a block starting with this action (root, root_aligned_<plane>)",
            ),
            f(
                "admissible",
                Utf8,
                false,
                None,
                "the safety mask at this step as JSON: primitives, planes, bin ranges",
            ),
            f(
                "violation",
                Utf8,
                true,
                None,
                "the safety rule the action breaks; null when admissible",
            ),
        ],
    )
}

/// Every token family's schema.
pub fn token_specs() -> Vec<ShardSchema> {
    vec![pit_spec(), tast_spec(), agt_spec()]
}

/// The file metadata of a token shard.
pub fn token_meta(spec: &ShardSchema, case_id: &str) -> ShardMeta {
    ShardMeta {
        family: spec.family.clone(),
        schema_version: spec.version,
        registry_hash: crate::tokenize::registry::registry_doc().hash,
        case_id: Some(case_id.into()),
        extra: BTreeMap::new(),
    }
}

pub(super) fn batch(
    spec: &ShardSchema,
    columns: Vec<ArrayRef>,
) -> Result<(SchemaRef, RecordBatch)> {
    let schema: SchemaRef = Arc::new(spec.to_arrow()?);
    let b = RecordBatch::try_new(schema.clone(), columns)
        .map_err(|e| Error::Config(format!("{} shard: {e}", spec.family)))?;
    Ok((schema, b))
}

pub(super) fn list3(values: Vec<Option<[f64; 3]>>) -> ArrayRef {
    use arrow_array::builder::{FixedSizeListBuilder, Float64Builder};
    let mut b = FixedSizeListBuilder::new(Float64Builder::new(), 3);
    for v in values {
        match v {
            Some(v) => {
                b.values().append_slice(&v);
                b.append(true);
            }
            None => {
                b.values().append_nulls(3);
                b.append(false);
            }
        }
    }
    Arc::new(b.finish())
}

/// The `pit` rows of a tokenized case.
pub fn pit_batch(case_id: &str, tokens: &CaseTokens) -> Result<(SchemaRef, RecordBatch)> {
    let img = &tokens.pit.images;
    let n = img.mips.len() + img.key_views.len();
    let mut kind = Vec::with_capacity(n);
    let mut view = Vec::with_capacity(n);
    let mut plane = Vec::with_capacity(n);
    let mut offset = Vec::with_capacity(n);
    let (mut w, mut h, mut sp) = (Vec::new(), Vec::new(), Vec::new());
    let (mut origin, mut u, mut v) = (Vec::new(), Vec::new(), Vec::new());
    let mut png: Vec<&[u8]> = Vec::with_capacity(n);
    for m in &img.mips {
        kind.push("mip");
        view.push(Some(m.view.as_str()));
        plane.push(None);
        offset.push(None);
        w.push(m.width as i32);
        h.push(m.height as i32);
        sp.push(m.spacing_mm);
        origin.push(None);
        u.push(Some(m.right_lps));
        v.push(Some(m.up_lps.map(|x| -x)));
        png.push(&m.png);
    }
    for k in &img.key_views {
        let g = &k.geometry;
        kind.push("key_view");
        view.push(None);
        plane.push(Some(k.plane.as_str()));
        offset.push(Some(k.offset_mm));
        w.push(g.width as i32);
        h.push(g.height as i32);
        sp.push(g.spacing_mm);
        origin.push(Some(g.origin_lps_mm));
        u.push(Some(g.u_lps));
        v.push(Some(g.v_lps));
        png.push(&k.png);
    }
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![case_id; n])),
        Arc::new(Int32Array::from_iter_values(0..n as i32)),
        Arc::new(StringArray::from(kind)),
        Arc::new(StringArray::from(view)),
        Arc::new(StringArray::from(plane)),
        Arc::new(Float64Array::from(offset)),
        Arc::new(Int32Array::from(w)),
        Arc::new(Int32Array::from(h)),
        Arc::new(Float64Array::from(sp)),
        list3(origin),
        list3(u),
        list3(v),
        Arc::new(BinaryArray::from(png)),
        Arc::new(StringArray::from_iter(
            (0..n).map(|i| (i == 0).then_some(tokens.pit.text.as_str())),
        )),
        Arc::new(Int32Array::from_iter(
            (0..n).map(|i| (i == 0).then_some(tokens.pit.tokens as i32)),
        )),
    ];
    batch(&pit_spec(), cols)
}

/// The `tast` rows of a tokenized case.
pub fn tast_batch(timeline: &Timeline, tokens: &CaseTokens) -> Result<(SchemaRef, RecordBatch)> {
    let t = &tokens.tast;
    let n = t.text.len();
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values(0..n as i64)),
        Arc::new(Int64Array::from_iter_values(
            (0..n).map(|k| timeline.grid.t(k)),
        )),
        Arc::new(Int32Array::from_iter_values(
            t.tokens.iter().map(|&x| x as i32),
        )),
        Arc::new(Int32Array::from_iter(
            t.rgbd_frame.iter().map(|f| f.map(|x| x as i32)),
        )),
        Arc::new(StringArray::from_iter_values(t.text.iter())),
    ];
    batch(&tast_spec(), cols)
}

/// The `agt` rows of a tokenized case.
pub fn agt_batch(tokens: &CaseTokens) -> Result<(SchemaRef, RecordBatch)> {
    let rows = &tokens.actions;
    let decoded: Vec<_> = rows
        .iter()
        .map(|r| r.action.map(|a| a.decode(Some(&tokens.anchor))))
        .collect();
    let json = |v: &crate::tokenize::safety::Admissible| {
        serde_json::to_string(v).map_err(|e| Error::Config(format!("agt shard: {e}")))
    };
    let admissible: Vec<String> = rows
        .iter()
        .map(|r| json(&r.admissible))
        .collect::<Result<_>>()?;
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Int32Array::from_iter_values(0..rows.len() as i32)),
        Arc::new(Int64Array::from_iter_values(
            rows.iter().map(|r| r.step as i64),
        )),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.t_ns))),
        Arc::new(Int64Array::from_iter_values(
            rows.iter().map(|r| r.console_line as i64),
        )),
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.primitive),
        )),
        Arc::new(StringArray::from_iter(decoded.iter().map(|d| {
            d.as_ref().and_then(|d| d.bone).map(|b| match b {
                crate::ingest::case::Bone::Femur => "femur",
                crate::ingest::case::Bone::Tibia => "tibia",
            })
        }))),
        Arc::new(StringArray::from_iter(
            decoded.iter().map(|d| d.as_ref().and_then(|d| d.plane)),
        )),
        Arc::new(StringArray::from_iter(
            rows.iter()
                .map(|r| r.action.is_some().then_some(r.text.as_str())),
        )),
        list3(
            decoded
                .iter()
                .map(|d| d.as_ref().and_then(|d| d.target_rel_mm))
                .collect(),
        ),
        Arc::new(Float64Array::from_iter(
            decoded.iter().map(|d| d.as_ref().and_then(|d| d.depth_mm)),
        )),
        Arc::new(Float64Array::from_iter(rows.iter().map(|r| {
            r.quantization_error_mm
                .is_finite()
                .then_some(r.quantization_error_mm)
        }))),
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.state.grammar_root()),
        )),
        Arc::new(StringArray::from(admissible)),
        Arc::new(StringArray::from_iter(
            rows.iter().map(|r| r.violation.as_deref()),
        )),
    ];
    batch(&agt_spec(), cols)
}
