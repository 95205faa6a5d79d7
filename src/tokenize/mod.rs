//! The tokenize stage: the token registry, bone segmentation, oblique reslicing and image
//! views, and the PIT, TAST and AGT blocks with their safety masks.

pub mod agt;
pub mod grammar;
pub mod mpr;
pub mod pit;
pub mod registry;
pub mod run;
pub mod safety;
pub mod segment;
pub mod tast;
pub mod text;
pub mod views;
