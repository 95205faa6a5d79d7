//! Export: versioned, checksummed Parquet shards (timeline, TAST, AGT, PIT) plus a
//! manifest, built case by case; [`nifti_write`] (NIfTI-1 with sform, qform and scaling)
//! serves `arthrocut volume`, the token folder's ROI tensor and the case generator.

pub mod build;
pub mod curation;
pub mod nifti_write;
pub mod parquet;
pub mod schema;
pub mod series;
pub mod timeline_shard;
pub mod token_shards;
pub mod validate;
