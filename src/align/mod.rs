//! Align: fits each stream's clock onto the reference clock and resamples all streams onto
//! the 25 ms grid (`Streams` → `Timeline`). [`clock`] fits one [`crate::time::ClockModel`]
//! per stream from its own evidence (sync events, arrival times) and records each fit with
//! its residuals and uncertainty for the provenance; [`motion`] calibrates the tracker's
//! measurement time (and the hand–eye transforms) against the robot from pose residuals,
//! seeded by [`latency`]'s angular-speed correlation; [`query`] holds the named time queries
//! and [`timeline`] the grid; [`run::align_case`] runs the stage.

pub mod clock;
pub mod latency;
pub mod motion;
pub mod query;
pub mod run;
pub mod timeline;
