//! Tokenize: turns a case and its timeline into PIT, TAST and AGT token rows through a
//! versioned registry. Not built yet: see the "Tokenize" issue.

pub mod grammar;
pub mod mpr;
pub mod registry;
