//! Trainer-facing exports of the samples, in the formats fine-tuning stacks read as they are
//! (image paths relative to the dataset root; one `<image>` per listed image):
//!
//! * `exports/qwen_vl/<split>/<case>.json` — Qwen-VL finetune JSON: a list of
//!   `{"id", "image" | "images", "conversations": [{"from": "human"}, {"from": "gpt"}]}`;
//! * `exports/messages/<split>/<case>.jsonl` — ms-swift and LLaMA-Factory (sharegpt)
//!   `{"messages": [system, user, assistant], "images": [...]}`;
//! * `exports/llamafactory/<split>/<case>.parquet` — the same rows as Parquet, with
//!   `dataset_info.json` at the dataset root naming both (`arthrocut_<split>`,
//!   `arthrocut_<split>_parquet`).

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder, StructBuilder};
use arrow_array::{ArrayRef, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Fields, Schema};
use serde_json::{Value, json};

use super::build::PreparedCase;
use super::parquet::{ParquetOptions, ShardMeta, write_shard};
use super::samples::{CaseSamples, Template, image_rel_path};
use crate::error::{Error, Result};
use crate::fsio::write_atomic;

/// The files written for one case, relative to the dataset root.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrainerFiles {
    /// Qwen-VL JSON.
    pub qwen_vl: String,
    /// ms-swift / LLaMA-Factory JSONL.
    pub messages: String,
    /// LLaMA-Factory Parquet.
    pub llamafactory: String,
}

fn to_json(v: &Value) -> Result<String> {
    serde_json::to_string(v).map_err(|e| Error::Config(format!("trainer export: {e}")))
}

/// Writes the three trainer files of a case.
pub fn write_trainer_exports(
    dataset: &Path,
    p: &PreparedCase,
    split: &str,
    cs: &CaseSamples,
    template: &Template,
) -> Result<TrainerFiles> {
    let id = &p.case.manifest.case_id;
    let rel = |fmt: &str, ext: &str| format!("exports/{fmt}/{split}/{id}.{ext}");
    let files = TrainerFiles {
        qwen_vl: rel("qwen_vl", "json"),
        messages: rel("messages", "jsonl"),
        llamafactory: rel("llamafactory", "parquet"),
    };
    // Written into a staging folder: the commit removes the case's copies in other splits.
    for f in [&files.qwen_vl, &files.messages, &files.llamafactory] {
        let d = dataset.join(f);
        let d = d.parent().expect("a folder");
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }

    let images_of = |k: usize| -> Vec<String> {
        cs.samples[k]
            .images
            .iter()
            .map(|im| image_rel_path(id, p, im))
            .collect()
    };
    let mut qwen = Vec::with_capacity(cs.samples.len());
    let mut jsonl = String::new();
    for (k, s) in cs.samples.iter().enumerate() {
        let images = images_of(k);
        let sid = format!("{id}/{:05}", s.index);
        let mut q = json!({
            "id": sid,
            "conversations": [
                {"from": "human", "value": s.prompt},
                {"from": "gpt", "value": s.target},
            ],
        });
        match images.len() {
            0 => {}
            1 => q["image"] = json!(images[0]),
            _ => q["images"] = json!(images),
        }
        qwen.push(q);
        let m = json!({
            "id": sid,
            "messages": [
                {"role": "system", "content": template.system},
                {"role": "user", "content": s.prompt},
                {"role": "assistant", "content": s.target},
            ],
            "images": images,
        });
        jsonl.push_str(&to_json(&m)?);
        jsonl.push('\n');
    }
    write_atomic(
        &dataset.join(&files.qwen_vl),
        (serde_json::to_string_pretty(&Value::Array(qwen))
            .map_err(|e| Error::Config(e.to_string()))?
            + "\n")
            .as_bytes(),
    )?;
    write_atomic(&dataset.join(&files.messages), jsonl.as_bytes())?;

    // LLaMA-Factory Parquet: messages list<struct<role, content>>, images list<utf8>.
    let msg_fields = Fields::from(vec![
        Field::new("role", DataType::Utf8, false),
        Field::new("content", DataType::Utf8, false),
    ]);
    let mut msgs = ListBuilder::new(StructBuilder::from_fields(msg_fields.clone(), 3));
    let mut imgs = ListBuilder::new(StringBuilder::new());
    for (k, s) in cs.samples.iter().enumerate() {
        for (role, content) in [
            ("system", template.system.as_str()),
            ("user", s.prompt.as_str()),
            ("assistant", s.target.as_str()),
        ] {
            let sb = msgs.values();
            sb.field_builder::<StringBuilder>(0)
                .expect("role")
                .append_value(role);
            sb.field_builder::<StringBuilder>(1)
                .expect("content")
                .append_value(content);
            sb.append(true);
        }
        msgs.append(true);
        for im in images_of(k) {
            imgs.values().append_value(im);
        }
        imgs.append(true);
    }
    let ids =
        StringArray::from_iter_values(cs.samples.iter().map(|s| format!("{id}/{:05}", s.index)));
    let msgs: ArrayRef = Arc::new(msgs.finish());
    let imgs: ArrayRef = Arc::new(imgs.finish());
    let schema = Arc::new(Schema::new(vec![
        Field::new("id", DataType::Utf8, false),
        Field::new("messages", msgs.data_type().clone(), false),
        Field::new("images", imgs.data_type().clone(), false),
    ]));
    let b = RecordBatch::try_new(schema.clone(), vec![Arc::new(ids), msgs, imgs])
        .map_err(|e| Error::Config(format!("llamafactory export: {e}")))?;
    let meta = ShardMeta {
        family: "llamafactory".into(),
        schema_version: 1,
        registry_hash: crate::tokenize::registry::registry_doc().hash,
        case_id: Some(id.clone()),
        extra: Default::default(),
    };
    write_shard(
        &dataset.join(&files.llamafactory),
        &schema,
        [Ok(b)],
        &meta,
        &ParquetOptions {
            rows_per_group: 256,
            ..ParquetOptions::default()
        },
    )?;
    Ok(files)
}

/// `dataset_info.json` for LLaMA-Factory (dataset_dir = the dataset root, so image paths
/// resolve against it): a JSONL and a Parquet entry per split that has cases.
pub fn dataset_info(splits: &BTreeSet<String>) -> Value {
    let mut info = serde_json::Map::new();
    let tags = json!({
        "role_tag": "role",
        "content_tag": "content",
        "user_tag": "user",
        "assistant_tag": "assistant",
        "system_tag": "system",
    });
    for s in splits {
        for (name, folder) in [
            (format!("arthrocut_{s}"), format!("exports/messages/{s}")),
            (
                format!("arthrocut_{s}_parquet"),
                format!("exports/llamafactory/{s}"),
            ),
        ] {
            info.insert(
                name,
                json!({
                    "file_name": folder,
                    "formatting": "sharegpt",
                    "columns": {"messages": "messages", "images": "images"},
                    "tags": tags,
                }),
            );
        }
    }
    Value::Object(info)
}
