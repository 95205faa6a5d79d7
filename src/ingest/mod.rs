//! Ingest: reads every modality of a case folder into typed values in each device's own
//! clock: the case contract ([`case`]), one module per stream format behind
//! [`stream::StreamReader`], and [`case_streams`] which resolves a case and reads them all.
//! The imaging readers (DICOM, NIfTI) arrive with their issue.

pub mod case;
pub mod case_streams;
pub mod column;
pub mod console;
#[cfg(all(target_arch = "x86_64", target_feature = "ssse3"))]
mod decimal;
pub mod deid;
pub mod dicom;
pub mod dicom_lengths;
pub(crate) mod mcap_foxglove;
pub mod mcap_robot;
pub mod ndi;
pub mod nifti;
pub mod plus;
pub mod png_clean;
pub mod preop;
pub mod rgbd;
pub mod rtde;
pub mod stats;
pub mod stream;
pub mod tracking_csv;
pub mod volume;
