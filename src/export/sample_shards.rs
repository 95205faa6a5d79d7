//! The training families: `samples` (one row per SFT sample with its supervised target and
//! auxiliary targets), `packs` (samples concatenated up to a token budget) and `frames` (the
//! RGB-D frames the samples carry, colour and 16-bit depth PNG bytes). `docs/shards.md`.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::builder::{Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, Float64Array, Int32Array, Int64Array, RecordBatch, StringArray,
};
use arrow_schema::SchemaRef;

use super::build::PreparedCase;
use super::parquet::ShardMeta;
use super::samples::{CaseSamples, Pack, SampleImage, SampleOptions, image_rel_path};
use super::schema::{FieldType, ListLen, ShardSchema};
use super::token_shards::{batch, f, family, list3};
use crate::error::{Error, Result};

/// Schema version of the `samples` family.
pub const SAMPLES_SCHEMA_VERSION: u32 = 1;
/// Schema version of the `packs` family.
pub const PACKS_SCHEMA_VERSION: u32 = 1;
/// Schema version of the `frames` family.
pub const FRAMES_SCHEMA_VERSION: u32 = 1;

/// File metadata key: the sample options as JSON.
pub const KEY_SAMPLE_OPTIONS: &str = "arthrocut.sample_options";
/// File metadata key: BLAKE3 of the instruction template.
pub const KEY_TEMPLATE_HASH: &str = "arthrocut.template_hash";
/// File metadata key: how token counts were made (`estimate`, `tokenizer.json blake3:<hash>`).
pub const KEY_TOKEN_COUNT: &str = "arthrocut.token_count";

fn with_keys(mut s: ShardSchema, keys: &[&str]) -> ShardSchema {
    s.metadata_keys.extend(keys.iter().map(|k| k.to_string()));
    s
}

/// The `samples` family.
pub fn samples_spec() -> ShardSchema {
    use FieldType::*;
    let v3 = Float64List(ListLen::Fixed(3));
    with_keys(
        family(
            "samples",
            SAMPLES_SCHEMA_VERSION,
            vec![
                f(
                    "sample_id",
                    Utf8,
                    false,
                    None,
                    "<case_id>/<sample_index>, unique in the dataset",
                ),
                f("case_id", Utf8, false, None, "the case"),
                f(
                    "split",
                    Utf8,
                    false,
                    None,
                    "train, val or test (by subject)",
                ),
                f(
                    "sample_index",
                    Int32,
                    false,
                    None,
                    "order of the sample in the case",
                ),
                f(
                    "action_index",
                    Int32,
                    false,
                    None,
                    "first target action (joins agt.action_index)",
                ),
                f(
                    "anchor_step",
                    Int64,
                    false,
                    None,
                    "last grid step of the window (t)",
                ),
                f(
                    "anchor_t_ns",
                    Int64,
                    false,
                    Some("ns"),
                    "grid time of the anchor step",
                ),
                f(
                    "window_first_step",
                    Int64,
                    false,
                    None,
                    "first grid step of the window",
                ),
                f(
                    "window_blocks",
                    Int32,
                    false,
                    None,
                    "TAST blocks in the window",
                ),
                f(
                    "phase_plane",
                    Utf8,
                    true,
                    None,
                    "plane of the resection phase at t; null between phases",
                ),
                f(
                    "intent",
                    Utf8,
                    false,
                    None,
                    "the task intent line (instruction template)",
                ),
                f(
                    "images",
                    Utf8List,
                    false,
                    None,
                    "image files, relative to the dataset root, in placeholder order",
                ),
                f(
                    "prompt",
                    Utf8,
                    false,
                    None,
                    "the user turn: images, PIT, intent, window, previous action",
                ),
                f(
                    "target",
                    Utf8,
                    false,
                    None,
                    "the target block <AGT>…</AGT>: the supervised span",
                ),
                f(
                    "grammar_root",
                    Utf8,
                    false,
                    None,
                    "grammar rule the target parses from",
                ),
                f(
                    "target_actions",
                    Int32,
                    false,
                    None,
                    "actions in the target (H, fewer at the end)",
                ),
                f(
                    "prompt_tokens",
                    Int32,
                    false,
                    None,
                    "tokens of the prompt incl. images (see arthrocut.token_count)",
                ),
                f("target_tokens", Int32, false, None, "tokens of the target"),
                f(
                    "pack_id",
                    Int32,
                    false,
                    None,
                    "the pack (packs.pack_id) holding this sample",
                ),
                f(
                    "active_plane",
                    Utf8,
                    true,
                    None,
                    "aux, plane grounding: plane of the first target action or phase",
                ),
                f(
                    "plane_normal",
                    v3.clone(),
                    true,
                    None,
                    "aux: its unit normal, CT LPS",
                ),
                f(
                    "plane_entry_rel_mm",
                    v3.clone(),
                    true,
                    Some("mm"),
                    "aux: its entry point relative to the knee centre",
                ),
                f(
                    "implied_delta_mm",
                    v3.clone(),
                    true,
                    Some("mm"),
                    "aux, SE(3) consistency: target − blade origin at t in the target bone's CT frame",
                ),
                f(
                    "delta_prev_mm",
                    v3,
                    true,
                    Some("mm"),
                    "aux, smoothness: target − previous action's target",
                ),
                f(
                    "delta_prev_depth_mm",
                    Float64,
                    true,
                    Some("mm"),
                    "aux, smoothness: CUT depth − previous CUT's on the plane",
                ),
                f(
                    "qa_flags",
                    Utf8,
                    true,
                    None,
                    "curation rules the window touches, comma-separated; null when none",
                ),
            ],
        ),
        &[KEY_SAMPLE_OPTIONS, KEY_TEMPLATE_HASH, KEY_TOKEN_COUNT],
    )
}

/// The `packs` family.
pub fn packs_spec() -> ShardSchema {
    use FieldType::*;
    with_keys(
        family(
            "packs",
            PACKS_SCHEMA_VERSION,
            vec![
                f(
                    "pack_id",
                    Int32,
                    false,
                    None,
                    "order of the pack in the case",
                ),
                f("case_id", Utf8, false, None, "the case"),
                f("split", Utf8, false, None, "split of the case"),
                f(
                    "sample_ids",
                    Utf8List,
                    false,
                    None,
                    "the packed samples in order",
                ),
                f(
                    "text",
                    Utf8,
                    false,
                    None,
                    "first prompt with PIT, later prompts without, each + target, windows joined by <SEP>",
                ),
                f(
                    "images",
                    Utf8List,
                    false,
                    None,
                    "image files of every window, in placeholder order",
                ),
                f(
                    "window_starts",
                    Int64List,
                    false,
                    None,
                    "byte offset of each window in text",
                ),
                f(
                    "supervised_starts",
                    Int64List,
                    false,
                    None,
                    "byte offset where each target starts",
                ),
                f(
                    "supervised_ends",
                    Int64List,
                    false,
                    None,
                    "byte offset where each target ends (exclusive)",
                ),
                f("tokens", Int32, false, None, "tokens of the pack"),
            ],
        ),
        &[KEY_SAMPLE_OPTIONS, KEY_TOKEN_COUNT],
    )
}

/// The `frames` family.
pub fn frames_spec() -> ShardSchema {
    use FieldType::*;
    family(
        "frames",
        FRAMES_SCHEMA_VERSION,
        vec![
            f(
                "frame_index",
                Int32,
                false,
                None,
                "row of the frame in the case's frames.csv order (tast.rgbd_frame)",
            ),
            f(
                "counter",
                Int64,
                false,
                None,
                "camera frame counter (unwrapped)",
            ),
            f(
                "t_ns",
                Int64,
                false,
                Some("ns"),
                "frame time on the reference clock",
            ),
            f(
                "t_device_ns",
                Int64,
                false,
                Some("ns"),
                "hardware timestamp, camera clock",
            ),
            f(
                "color_path",
                Utf8,
                false,
                None,
                "the colour file in the dataset, relative to the root",
            ),
            f(
                "color",
                Binary,
                false,
                None,
                "colour image bytes as recorded (PNG or JPEG)",
            ),
            f(
                "depth_png",
                Binary,
                false,
                None,
                "16-bit depth PNG as recorded",
            ),
            f("width", Int32, false, Some("px"), "image width"),
            f("height", Int32, false, Some("px"), "image height"),
            f(
                "depth_scale_m",
                Float64,
                false,
                Some("m"),
                "metres per depth unit",
            ),
        ],
    )
}

/// The training families' schemas.
pub fn sample_specs() -> Vec<ShardSchema> {
    vec![samples_spec(), packs_spec(), frames_spec()]
}

/// File metadata of a training shard.
pub fn sample_meta(
    spec: &ShardSchema,
    case_id: &str,
    opts: &SampleOptions,
    settings: &super::build::DatasetSettings,
) -> ShardMeta {
    let mut m = super::token_shards::token_meta(spec, case_id);
    let mut extra = BTreeMap::new();
    if spec.metadata_keys.iter().any(|k| k == KEY_SAMPLE_OPTIONS) {
        extra.insert(
            KEY_SAMPLE_OPTIONS.to_string(),
            serde_json::to_string(opts).unwrap_or_default(),
        );
    }
    if spec.metadata_keys.iter().any(|k| k == KEY_TEMPLATE_HASH) {
        extra.insert(
            KEY_TEMPLATE_HASH.to_string(),
            settings.template_hash.clone(),
        );
    }
    if spec.metadata_keys.iter().any(|k| k == KEY_TOKEN_COUNT) {
        extra.insert(KEY_TOKEN_COUNT.to_string(), settings.token_count.clone());
    }
    m.extra = extra;
    m
}

fn str_lists(rows: impl Iterator<Item = Vec<String>>) -> ArrayRef {
    let mut b = ListBuilder::new(StringBuilder::new());
    for r in rows {
        for s in r {
            b.values().append_value(s);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

fn int_lists(rows: impl Iterator<Item = Vec<i64>>) -> ArrayRef {
    let mut b = ListBuilder::new(Int64Builder::new());
    for r in rows {
        b.values().append_slice(&r);
        b.append(true);
    }
    Arc::new(b.finish())
}

/// The `samples` rows of a case.
pub fn samples_batch(
    p: &PreparedCase,
    split: &str,
    cs: &CaseSamples,
    pack_of: &[usize],
) -> Result<(SchemaRef, RecordBatch)> {
    let id = &p.case.manifest.case_id;
    let s = &cs.samples;
    let tl = &p.aligned.timeline;
    let i32s = |g: &dyn Fn(&super::samples::Sample) -> usize| -> ArrayRef {
        Arc::new(Int32Array::from_iter_values(s.iter().map(|x| g(x) as i32)))
    };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            s.iter().map(|x| format!("{id}/{:05}", x.index)),
        )),
        Arc::new(StringArray::from_iter_values(s.iter().map(|_| id.as_str()))),
        Arc::new(StringArray::from_iter_values(s.iter().map(|_| split))),
        i32s(&|x| x.index),
        i32s(&|x| x.action_index),
        Arc::new(Int64Array::from_iter_values(
            s.iter()
                .map(|x| *x.window_steps.last().expect("window") as i64),
        )),
        Arc::new(Int64Array::from_iter_values(
            s.iter()
                .map(|x| tl.grid.t(*x.window_steps.last().expect("window"))),
        )),
        Arc::new(Int64Array::from_iter_values(
            s.iter().map(|x| x.window_steps[0] as i64),
        )),
        i32s(&|x| x.window_steps.len()),
        Arc::new(StringArray::from_iter(s.iter().map(|x| x.phase_plane))),
        Arc::new(StringArray::from_iter_values(
            s.iter().map(|x| x.intent.as_str()),
        )),
        str_lists(s.iter().map(|x| {
            x.images
                .iter()
                .map(|im| image_rel_path(id, p, im))
                .collect()
        })),
        Arc::new(StringArray::from_iter_values(
            s.iter().map(|x| x.prompt.as_str()),
        )),
        Arc::new(StringArray::from_iter_values(
            s.iter().map(|x| x.target.as_str()),
        )),
        Arc::new(StringArray::from_iter_values(
            s.iter().map(|x| x.grammar_root.as_str()),
        )),
        i32s(&|x| x.target_actions),
        i32s(&|x| x.prompt_tokens),
        i32s(&|x| x.target_tokens),
        Arc::new(Int32Array::from_iter_values(
            (0..s.len()).map(|k| pack_of[k] as i32),
        )),
        Arc::new(StringArray::from_iter(s.iter().map(|x| x.aux.active_plane))),
        list3(s.iter().map(|x| x.aux.plane_normal).collect()),
        list3(s.iter().map(|x| x.aux.plane_entry_rel_mm).collect()),
        list3(s.iter().map(|x| x.aux.implied_delta_mm).collect()),
        list3(s.iter().map(|x| x.aux.delta_prev_mm).collect()),
        Arc::new(Float64Array::from_iter(
            s.iter().map(|x| x.aux.delta_prev_depth_mm),
        )),
        Arc::new(StringArray::from_iter(
            s.iter()
                .map(|x| (!x.qa_flags.is_empty()).then(|| x.qa_flags.join(","))),
        )),
    ];
    batch(&samples_spec(), cols)
}

/// The `packs` rows of a case.
pub fn packs_batch(
    p: &PreparedCase,
    split: &str,
    cs: &CaseSamples,
    packs: &[Pack],
) -> Result<(SchemaRef, RecordBatch)> {
    let id = &p.case.manifest.case_id;
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Int32Array::from_iter_values(0..packs.len() as i32)),
        Arc::new(StringArray::from_iter_values(
            packs.iter().map(|_| id.as_str()),
        )),
        Arc::new(StringArray::from_iter_values(packs.iter().map(|_| split))),
        str_lists(packs.iter().map(|k| {
            k.samples
                .iter()
                .map(|&j| format!("{id}/{:05}", cs.samples[j].index))
                .collect()
        })),
        Arc::new(StringArray::from_iter_values(
            packs.iter().map(|k| k.text.as_str()),
        )),
        str_lists(packs.iter().map(|k| {
            k.samples
                .iter()
                .flat_map(|&j| cs.samples[j].images.iter())
                .map(|im| image_rel_path(id, p, im))
                .collect()
        })),
        int_lists(
            packs
                .iter()
                .map(|k| k.window_starts.iter().map(|&x| x as i64).collect()),
        ),
        int_lists(
            packs
                .iter()
                .map(|k| k.supervised.iter().map(|x| x.0 as i64).collect()),
        ),
        int_lists(
            packs
                .iter()
                .map(|k| k.supervised.iter().map(|x| x.1 as i64).collect()),
        ),
        Arc::new(Int32Array::from_iter_values(
            packs.iter().map(|k| k.tokens as i32),
        )),
    ];
    batch(&packs_spec(), cols)
}

/// The RGB-D frames the samples carry, sorted by frame index.
pub fn sample_frames(cs: &CaseSamples) -> Vec<u32> {
    let mut v: Vec<u32> = cs
        .samples
        .iter()
        .flat_map(|s| s.images.iter())
        .filter_map(|im| match im {
            SampleImage::Frame(f) => Some(*f),
            SampleImage::KeyView(_) => None,
        })
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// The `frames` rows: every frame a sample carries, with its recorded bytes.
pub fn frames_batch(
    p: &PreparedCase,
    frames: &[u32],
    lim: &crate::ingest::png_clean::PngLimits,
) -> Result<(SchemaRef, RecordBatch)> {
    let id = &p.case.manifest.case_id;
    let (index, report) = match &p.streams.rgbd {
        Some(x) => x,
        None if frames.is_empty() => {
            return batch(&frames_spec(), empty_frames_columns());
        }
        None => {
            return Err(Error::Config(
                "samples name frames of a case without RGB-D".into(),
            ));
        }
    };
    use rayon::prelude::*;
    let bytes: Vec<(Vec<u8>, Vec<u8>)> = frames
        .par_iter()
        .map(|&k| {
            let fr = &index.frames[k as usize];
            // Checked in full and without identifying chunks (ingest::png_clean).
            Ok((
                crate::ingest::png_clean::read_clean_image(&fr.color, lim)?.bytes,
                crate::ingest::png_clean::read_clean_png(&fr.depth, lim)?.bytes,
            ))
        })
        .collect::<Result<_>>()?;
    let cam = &p.aligned.timeline.clocks.camera;
    let cal = &report.calibration;
    let fr = |k: &u32| &index.frames[*k as usize];
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Int32Array::from_iter_values(
            frames.iter().map(|&k| k as i32),
        )),
        Arc::new(Int64Array::from_iter_values(
            frames.iter().map(|k| fr(k).counter as i64),
        )),
        Arc::new(Int64Array::from_iter_values(
            frames.iter().map(|k| cam.to_reference(fr(k).t_dev_ns)),
        )),
        Arc::new(Int64Array::from_iter_values(
            frames.iter().map(|k| fr(k).t_dev_ns),
        )),
        Arc::new(StringArray::from_iter_values(
            frames
                .iter()
                .map(|&k| image_rel_path(id, p, &SampleImage::Frame(k))),
        )),
        Arc::new(BinaryArray::from_iter_values(bytes.iter().map(|b| &b.0))),
        Arc::new(BinaryArray::from_iter_values(bytes.iter().map(|b| &b.1))),
        Arc::new(Int32Array::from_iter_values(
            frames.iter().map(|_| cal.color.width as i32),
        )),
        Arc::new(Int32Array::from_iter_values(
            frames.iter().map(|_| cal.color.height as i32),
        )),
        Arc::new(Float64Array::from_iter_values(
            frames.iter().map(|_| cal.depth_scale),
        )),
    ];
    batch(&frames_spec(), cols)
}

fn empty_frames_columns() -> Vec<ArrayRef> {
    vec![
        Arc::new(Int32Array::from(Vec::<i32>::new())),
        Arc::new(Int64Array::from(Vec::<i64>::new())),
        Arc::new(Int64Array::from(Vec::<i64>::new())),
        Arc::new(Int64Array::from(Vec::<i64>::new())),
        Arc::new(StringArray::from(Vec::<&str>::new())),
        Arc::new(BinaryArray::from(Vec::<&[u8]>::new())),
        Arc::new(BinaryArray::from(Vec::<&[u8]>::new())),
        Arc::new(Int32Array::from(Vec::<i32>::new())),
        Arc::new(Int32Array::from(Vec::<i32>::new())),
        Arc::new(Float64Array::from(Vec::<f64>::new())),
    ]
}
