//! arthrocut turns recorded robotic knee-arthroplasty cases into versioned Parquet training
//! datasets for a vision-language-action policy.
//!
//! The stages point one way — [`ingest`] ← [`align`] ← [`tokenize`] ← [`export`] ← [`report`] ← `cli` —
//! over the small shared modules [`error`], [`fsio`], [`time`] and [`geom`]. [`synth`] writes synthetic
//! cases with known ground truth; no pipeline stage imports it. [`eval`] scores executed cuts against
//! the plan (Chamfer deviation, success, SPL; `docs/evaluation.md`) over [`ingest::case`] and [`geom`].

pub mod align;
pub mod cli;
pub mod error;
pub mod eval;
pub mod export;
pub mod fsio;
pub mod geom;
pub mod ingest;
pub mod report;
pub mod synth;
pub mod time;
pub mod tokenize;

pub use error::{Error, Result};
