//! The synthetic case generator: writes a complete case folder, in the formats real
//! equipment writes, plus a `ground_truth/` folder that only tests read.

pub mod anatomy;
pub mod dicom_write;
pub mod kinematics;
pub mod mcap_write;
pub mod nifti_write;
pub mod scenario;
