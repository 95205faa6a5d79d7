//! Export: writes token rows as versioned, checksummed Parquet shards plus a manifest.
//! Not built yet: see the "Export" issue.
