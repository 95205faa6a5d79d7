//! Align: fits each stream's clock onto the reference clock and resamples all streams onto
//! the 25 ms grid (`Streams` → `Timeline`). Built so far: [`clock`], which fits one
//! [`crate::time::ClockModel`] per stream from its own evidence (sync events, arrival
//! times); the resampling onto the grid is not built yet (see the "Align" issue).

pub mod clock;
pub mod latency;
pub mod query;
pub mod timeline;
