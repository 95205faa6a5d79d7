//! Export: writes token rows as versioned, checksummed Parquet shards plus a manifest.
//! The shard writers arrive with the "Export" issue; [`nifti_write`] (NIfTI-1 with sform,
//! qform and scaling) serves `arthrocut volume` and the case generator.

pub mod nifti_write;
pub mod parquet;
pub mod schema;
pub mod timeline_shard;
