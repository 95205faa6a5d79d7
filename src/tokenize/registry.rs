//! The token registry: every quantized field (unit, range, bin count, token prefix) and every
//! keyword token, versioned and hashed, so that tokenization, training and constrained
//! decoding share one vocabulary. Each bin is one added token (`<POS_0512>`), never digits
//! that a BPE tokenizer would split.
//!
//! Bins are uniform over a closed range `[min, max]`: `quantize(x) = ⌊(x − min)/w⌋` (the top
//! edge belongs to the last bin) and `dequantize(b)` is the bin centre, so
//! `quantize(dequantize(b)) == b` and `|dequantize(quantize(x)) − x| ≤ w/2`. A value outside
//! its range is an error the caller counts for QA — never clipped silently.

use serde::Serialize;

/// Registry format version; bump when any field, range, bin count or keyword changes.
pub const REGISTRY_VERSION: u32 = 2;

/// One quantized field.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Quantizer {
    /// Field name, e.g. `position_mm`.
    pub name: &'static str,
    /// Token prefix: bin `b` is the token `<PREFIX_b>` (zero-padded to the bin count's width).
    pub prefix: &'static str,
    /// Physical unit of the value.
    pub unit: &'static str,
    /// What the value is, in one line.
    pub meaning: &'static str,
    /// Lower edge of the range.
    pub min: f64,
    /// Upper edge of the range (inclusive: it falls in the last bin).
    pub max: f64,
    /// Number of bins.
    pub bins: u32,
}

/// A value outside its quantizer's range (or not a number).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, thiserror::Error)]
#[error("{field} = {value} is outside [{min}, {max}]")]
pub struct OutOfRange {
    /// Field name.
    pub field: &'static str,
    /// The value.
    pub value: f64,
    /// Range start.
    pub min: f64,
    /// Range end.
    pub max: f64,
}

impl Quantizer {
    /// Bin width, in the field's unit.
    pub fn bin_width(&self) -> f64 {
        (self.max - self.min) / f64::from(self.bins)
    }

    /// The bin of `x`; an error outside `[min, max]` or for NaN.
    pub fn quantize(&self, x: f64) -> Result<u32, OutOfRange> {
        if !(x >= self.min && x <= self.max) {
            return Err(OutOfRange {
                field: self.name,
                value: x,
                min: self.min,
                max: self.max,
            });
        }
        let b = ((x - self.min) / self.bin_width()).floor();
        Ok((b as u32).min(self.bins - 1))
    }

    /// The centre of bin `b` (`None` for a bin outside the field).
    pub fn dequantize(&self, b: u32) -> Option<f64> {
        (b < self.bins).then(|| self.min + (f64::from(b) + 0.5) * self.bin_width())
    }

    /// Digits of a bin index in its token.
    pub(crate) fn digits(&self) -> usize {
        let (mut n, mut d) = ((self.bins - 1).max(1), 1);
        while n >= 10 {
            n /= 10;
            d += 1;
        }
        d
    }

    /// The token of bin `b`, e.g. `<POS_0512>`.
    pub fn token(&self, b: u32) -> String {
        format!("<{}_{:0width$}>", self.prefix, b, width = self.digits())
    }

    /// The bin a token names, if it is one of this field's tokens.
    pub fn parse_token(&self, token: &str) -> Option<u32> {
        let body = token.strip_prefix('<')?.strip_suffix('>')?;
        let digits = body.strip_prefix(self.prefix)?.strip_prefix('_')?;
        if digits.len() != self.digits() || !digits.bytes().all(|c| c.is_ascii_digit()) {
            return None;
        }
        digits.parse().ok().filter(|&b| b < self.bins)
    }
}

/// The quantized fields, in registry order. Positions and distances are in a bone frame
/// (or relative to the planned plane), angles relative to the plan, so that the bounded
/// ranges hold and rotations need no discontinuous representation.
pub const QUANTIZERS: &[Quantizer] = &[
    Quantizer {
        name: "position_mm",
        prefix: "POS",
        unit: "mm",
        meaning: "a coordinate in a bone's CT frame relative to the knee centre (landmarks, MOVE targets, tool origins)",
        min: -128.0,
        max: 128.0,
        bins: 1024,
    },
    Quantizer {
        name: "plane_distance_mm",
        prefix: "DIST",
        unit: "mm",
        meaning: "signed distance of the blade origin from the active planned plane",
        min: -25.6,
        max: 25.6,
        bins: 512,
    },
    Quantizer {
        name: "tilt_deg",
        prefix: "TILT",
        unit: "deg",
        meaning: "blade tilt about each in-plane axis of the planned plane (bounded: ±12.8°)",
        min: -12.8,
        max: 12.8,
        bins: 256,
    },
    Quantizer {
        name: "depth_mm",
        prefix: "DEPTH",
        unit: "mm",
        meaning: "saw travel along the cut direction from the entry point (CUT depth)",
        min: 0.0,
        max: 102.4,
        bins: 1024,
    },
    Quantizer {
        name: "joint_rad",
        prefix: "Q",
        unit: "rad",
        meaning: "robot joint angle (UR5e joint limits ±2π)",
        min: -std::f64::consts::TAU,
        max: std::f64::consts::TAU,
        bins: 1024,
    },
    Quantizer {
        name: "joint_velocity_rad_s",
        prefix: "QD",
        unit: "rad/s",
        meaning: "robot joint velocity (UR5e limit π rad/s; the range leaves room for measured overshoot)",
        min: -std::f64::consts::TAU,
        max: std::f64::consts::TAU,
        bins: 512,
    },
    Quantizer {
        name: "joint_torque_nm",
        prefix: "TAU",
        unit: "N·m",
        meaning: "robot joint torque (UR5e base/shoulder limit 150 N·m)",
        min: -160.0,
        max: 160.0,
        bins: 256,
    },
    Quantizer {
        name: "workspace_mm",
        prefix: "WS",
        unit: "mm",
        meaning: "a coarse coordinate in a bone's CT frame relative to the knee centre for tracked poses anywhere in the robot's reach (TAST)",
        min: -1024.0,
        max: 1024.0,
        bins: 2048,
    },
    Quantizer {
        name: "unit_component",
        prefix: "U",
        unit: "1",
        meaning: "a component of a unit vector (plane normals, principal axes, the two rotation-matrix columns of a 6D rotation)",
        min: -1.0,
        max: 1.0,
        bins: 2048,
    },
    Quantizer {
        name: "camera_range_mm",
        prefix: "RNG",
        unit: "mm",
        meaning: "RGB-D depth summary: distance from the camera along its optical axis",
        min: 0.0,
        max: 2560.0,
        bins: 256,
    },
    Quantizer {
        name: "volume_ml",
        prefix: "VOL",
        unit: "ml",
        meaning: "segmented bone volume within the CT field of view",
        min: 0.0,
        max: 1024.0,
        bins: 256,
    },
];

/// Keyword tokens: blocks, primitives, roles, the missing-value marker and separators.
pub const KEYWORDS: &[&str] = &[
    "<PIT>",
    "</PIT>",
    "<TAST>",
    "</TAST>",
    "<AGT>",
    "</AGT>",
    "<SEP>",
    "<NA>",
    "<MOVE>",
    "<ALIGN>",
    "<CUT>",
    "<EE>",
    "<FEMUR>",
    "<TIBIA>",
    "<BLADE>",
    "<ROBOT>",
    "<PREV>",
    "<LANDMARK>",
    "<PLANE>",
    "<RGBD>",
    "<JOINT>",
    "<OOR>",
    "<FAR>",
    "<AXES>",
    "<EXTENT>",
    "<DESC>",
];

/// Landmarks the PIT block names, in block order (`docs/case-format.md` §plan); a plan's other
/// landmarks are counted in QA, not tokenized.
pub const LANDMARK_IDS: [&str; 10] = [
    "knee_centre",
    "femur_medial_epicondyle",
    "femur_lateral_epicondyle",
    "femur_medial_posterior_condyle",
    "femur_lateral_posterior_condyle",
    "femur_distal_point",
    "femur_mechanical_axis_proximal",
    "tibial_plateau_centre",
    "tibial_tubercle",
    "tibia_mechanical_axis_distal",
];

/// Landmark tokens, one per [`LANDMARK_IDS`] entry (`<LM_knee_centre>`).
pub fn landmark_tokens() -> Vec<String> {
    LANDMARK_IDS.iter().map(|l| format!("<LM_{l}>")).collect()
}

/// Plane tokens, one per planned cut (the ids of `plan.json`).
pub fn plane_tokens() -> Vec<String> {
    crate::ingest::case::PLANE_IDS
        .iter()
        .map(|p| format!("<PLANE_{p}>"))
        .collect()
}

/// The quantizer called `name`.
pub fn quantizer(name: &str) -> Option<&'static Quantizer> {
    QUANTIZERS.iter().find(|q| q.name == name)
}

/// Every added token in registry order: keywords, planes, then each field's bins.
pub fn all_tokens() -> Vec<String> {
    let mut t: Vec<String> = KEYWORDS.iter().map(|s| s.to_string()).collect();
    t.extend(plane_tokens());
    t.extend(landmark_tokens());
    for q in QUANTIZERS {
        t.extend((0..q.bins).map(|b| q.token(b)));
    }
    t
}

/// The machine-readable registry (`schemas/token-registry.json`).
#[derive(Debug, Clone, Serialize)]
pub struct RegistryDoc {
    /// [`REGISTRY_VERSION`].
    pub version: u32,
    /// BLAKE3 (hex) of this document's compact JSON with `hash` empty.
    pub hash: String,
    /// Keyword tokens.
    pub keywords: Vec<String>,
    /// Plane tokens.
    pub planes: Vec<String>,
    /// Landmark tokens.
    pub landmarks: Vec<String>,
    /// Quantized fields with their bin width and first/last token.
    pub fields: Vec<FieldDoc>,
    /// Number of added tokens in all.
    pub token_count: usize,
}

/// One field of [`RegistryDoc`].
#[derive(Debug, Clone, Serialize)]
pub struct FieldDoc {
    /// The quantizer.
    #[serde(flatten)]
    pub quantizer: Quantizer,
    /// Bin width.
    pub bin_width: f64,
    /// Token of bin 0.
    pub first_token: String,
    /// Token of the last bin.
    pub last_token: String,
}

/// The registry document with its hash.
pub fn registry_doc() -> RegistryDoc {
    let fields: Vec<FieldDoc> = QUANTIZERS
        .iter()
        .map(|q| FieldDoc {
            quantizer: *q,
            bin_width: q.bin_width(),
            first_token: q.token(0),
            last_token: q.token(q.bins - 1),
        })
        .collect();
    let mut doc = RegistryDoc {
        version: REGISTRY_VERSION,
        hash: String::new(),
        keywords: KEYWORDS.iter().map(|s| s.to_string()).collect(),
        planes: plane_tokens(),
        landmarks: landmark_tokens(),
        fields,
        token_count: all_tokens().len(),
    };
    let canonical = serde_json::to_vec(&doc).expect("registry serializes");
    doc.hash = blake3::hash(&canonical).to_hex().to_string();
    doc
}

/// Hugging Face `added_tokens`-style list for `tokenizer.add_tokens(…)`: every token
/// `special: false` (special tokens vanish from decoded text with `skip_special_tokens`).
pub fn added_tokens_json() -> serde_json::Value {
    serde_json::json!({
        "registry_version": REGISTRY_VERSION,
        "registry_hash": registry_doc().hash,
        "added_tokens": all_tokens().iter().map(|t| serde_json::json!({
            "content": t,
            "single_word": false,
            "lstrip": false,
            "rstrip": false,
            "normalized": false,
            "special": false,
        })).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};

    use super::*;

    #[test]
    fn every_bin_round_trips_and_every_value_is_within_half_a_bin() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        for q in QUANTIZERS {
            let w = q.bin_width();
            for b in 0..q.bins {
                let x = q.dequantize(b).unwrap();
                assert_eq!(q.quantize(x).unwrap(), b, "{} bin {b}", q.name);
                assert_eq!(q.parse_token(&q.token(b)), Some(b), "{}", q.token(b));
            }
            assert_eq!(q.dequantize(q.bins), None);
            for x in (0..20_000)
                .map(|_| rng.random_range(q.min..=q.max))
                .chain([q.min, q.max])
            {
                let b = q.quantize(x).unwrap();
                let err = (q.dequantize(b).unwrap() - x).abs();
                assert!(
                    err <= 0.5 * w * (1.0 + 1e-12),
                    "{} {x}: error {err} > half bin {}",
                    q.name,
                    w / 2.0
                );
            }
        }
    }

    #[test]
    fn out_of_range_values_are_errors_not_clipped() {
        let q = quantizer("tilt_deg").unwrap();
        for x in [12.8000001, -13.0, f64::NAN, f64::INFINITY] {
            let e = q.quantize(x).unwrap_err();
            assert_eq!(e.field, "tilt_deg");
        }
        assert_eq!(q.quantize(12.8).unwrap(), 255);
        assert_eq!(q.quantize(-12.8).unwrap(), 0);
        assert_eq!(q.bin_width(), 0.1);
        assert_eq!(quantizer("position_mm").unwrap().bin_width(), 0.25);
    }

    #[test]
    fn tokens_are_unique_and_foreign_tokens_do_not_parse() {
        let all = all_tokens();
        let set: std::collections::BTreeSet<&String> = all.iter().collect();
        assert_eq!(set.len(), all.len(), "duplicate tokens");
        let pos = quantizer("position_mm").unwrap();
        for bad in [
            "<POS_1024>",
            "<POS_512>",
            "<POS_0x12>",
            "POS_0512",
            "<QD_0001>",
            "<POS_-001>",
        ] {
            assert_eq!(pos.parse_token(bad), None, "{bad}");
        }
        // Prefixes must not shadow each other (Q vs QD).
        assert_eq!(
            quantizer("joint_rad").unwrap().parse_token("<QD_0001>"),
            None
        );
    }

    #[test]
    fn the_registry_has_a_stable_hash_and_added_tokens_are_not_special() {
        let a = registry_doc();
        assert_eq!(a.hash, registry_doc().hash);
        assert_eq!(a.hash.len(), 64);
        let j = added_tokens_json();
        let list = j["added_tokens"].as_array().unwrap();
        assert_eq!(list.len(), a.token_count);
        assert!(list.iter().all(|t| t["special"] == false));
    }

    #[test]
    fn the_committed_registry_file_is_current() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas/token-registry.json");
        let want = serde_json::to_string_pretty(&registry_doc()).unwrap() + "\n";
        let have = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            have == want,
            "schemas/token-registry.json is stale: regenerate it with `arthrocut registry --out schemas/token-registry.json`"
        );
    }
}
