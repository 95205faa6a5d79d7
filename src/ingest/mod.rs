//! Ingest: reads every modality of a case folder into typed values in each device's own
//! clock. This issue provides the case contract ([`case`]); the per-format readers
//! (DICOM, NIfTI, NDI, RTDE, MCAP, RGB-D, console) arrive with the ingest issues.

pub mod case;
