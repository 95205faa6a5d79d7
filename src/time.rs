//! Time as a typed axis: every timestamp is `i64` nanoseconds in a named clock, and a
//! [`ClockModel`] maps one device clock onto the case's reference clock.

use serde::{Deserialize, Serialize};

/// Nanoseconds per second.
pub const NS_PER_S: i64 = 1_000_000_000;

/// Converts seconds (f64) to integer nanoseconds, rounding to nearest.
pub fn secs_to_ns(s: f64) -> i64 {
    (s * NS_PER_S as f64).round() as i64
}

/// Converts integer nanoseconds to seconds.
pub fn ns_to_secs(ns: i64) -> f64 {
    ns as f64 / NS_PER_S as f64
}

/// Affine map from a device clock to the reference clock:
/// `t_ref = reference_epoch_ns + (t_dev − device_epoch_ns) · (1 + skew_ppm·1e-6)`.
///
/// The epochs keep the arithmetic well conditioned: device clocks count from boot or from
/// the Unix epoch, and multiplying 1.7e18 ns by a 20 ppm skew would shift by hours.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClockModel {
    /// A device timestamp, usually the first sample's.
    pub device_epoch_ns: i64,
    /// The reference time at `device_epoch_ns`.
    pub reference_epoch_ns: i64,
    /// Rate error of the device clock in parts per million (positive: device runs slow).
    pub skew_ppm: f64,
}

impl ClockModel {
    /// The identity map (the reference clock itself).
    pub const IDENTITY: ClockModel = ClockModel {
        device_epoch_ns: 0,
        reference_epoch_ns: 0,
        skew_ppm: 0.0,
    };

    /// Device time → reference time.
    pub fn to_reference(&self, t_dev_ns: i64) -> i64 {
        let d = (t_dev_ns - self.device_epoch_ns) as f64;
        self.reference_epoch_ns
            + (t_dev_ns - self.device_epoch_ns)
            + (d * self.skew_ppm * 1e-6).round() as i64
    }

    /// Reference time → device time (exact inverse up to 1 ns rounding).
    pub fn to_device(&self, t_ref_ns: i64) -> i64 {
        let r = (t_ref_ns - self.reference_epoch_ns) as f64;
        let d = r / (1.0 + self.skew_ppm * 1e-6);
        self.device_epoch_ns + d.round() as i64
    }

    /// The constant offset of the model written as `t_ref = t_dev' · (1+skew) + offset`
    /// with `t_dev' = t_dev − device_epoch_ns`.
    pub fn offset_ns(&self) -> i64 {
        self.reference_epoch_ns - self.device_epoch_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_round_trip_is_within_a_nanosecond() {
        let c = ClockModel {
            device_epoch_ns: 51_234_500_000_000,
            reference_epoch_ns: 1_772_442_840_000_000_000,
            skew_ppm: -17.25,
        };
        for dt in [
            0i64,
            1,
            999_999_999,
            3_600 * NS_PER_S,
            7_200 * NS_PER_S + 17,
        ] {
            let t_dev = c.device_epoch_ns + dt;
            let t_ref = c.to_reference(t_dev);
            assert!((c.to_device(t_ref) - t_dev).abs() <= 1, "dt={dt}");
        }
        // One hour of device time at −17.25 ppm is 62.1 ms short on the reference clock.
        let hour = c.to_reference(c.device_epoch_ns + 3_600 * NS_PER_S) - c.reference_epoch_ns;
        assert_eq!(hour, 3_600 * NS_PER_S - 62_100_000);
    }
}
