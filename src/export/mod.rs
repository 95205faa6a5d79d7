//! Export: versioned, checksummed Parquet shards (timeline, TAST, AGT, PIT) plus a
//! manifest, built case by case; [`nifti_write`] (NIfTI-1 with sform, qform and scaling)
//! serves `arthrocut volume`, the token folder's ROI tensor and the case generator.

pub mod build;
pub mod build_all;
pub mod commit;
pub mod curation;
pub mod nifti_write;
pub mod parquet;
pub mod sample_shards;
pub mod samples;
pub mod schema;
pub mod series;
pub mod splits;
pub mod stats;
pub mod timeline_shard;
pub mod token_shards;
pub mod trainer;
pub mod validate;
