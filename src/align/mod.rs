//! Align: fits each stream's clock onto the reference clock and resamples all streams onto
//! the 25 ms grid (`Streams` → `Timeline`). Not built yet: see the "Align" issue. The
//! clock model it fits is [`crate::time::ClockModel`].
