//! The tokenize stage: the token registry, oblique reslicing for the key views, and the PIT,
//! TAST and AGT blocks with their safety masks.

pub mod agt;
pub mod mpr;
pub mod registry;
pub mod safety;
pub mod tast;
pub mod text;
