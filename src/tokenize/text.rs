//! Token text: the knee-centre anchor every tokenized position is relative to, and a writer
//! that appends registry tokens to a block while counting them and the values it could not
//! bin (written `<OOR>`, never clipped).

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::ingest::case::Plan;

use super::registry::{OutOfRange, Quantizer};

/// The plan landmark tokenized positions are relative to.
pub const ANCHOR_LANDMARK: &str = "knee_centre";

/// The reference point of tokenized positions: the plan's `knee_centre` (CT LPS mm). Positions
/// relative to it stay inside the registry's ±128 mm for any knee, wherever the CT origin is.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct KneeAnchor {
    /// The knee centre, CT LPS mm.
    pub knee_centre_mm: [f64; 3],
}

impl KneeAnchor {
    /// The anchor of `plan` (read from `plan_path`); an error when the plan has no
    /// `knee_centre` landmark.
    pub fn from_plan(plan: &Plan, plan_path: &Path) -> Result<KneeAnchor> {
        let l = plan.landmarks.get(ANCHOR_LANDMARK).ok_or_else(|| {
            Error::invalid(
                plan_path,
                format!(
                    "landmarks: {ANCHOR_LANDMARK:?} is missing; tokenized positions are relative to it"
                ),
            )
        })?;
        Ok(KneeAnchor {
            knee_centre_mm: l.position_mm,
        })
    }

    /// `p_mm` (CT LPS) relative to the knee centre.
    pub fn relative(&self, p_mm: [f64; 3]) -> [f64; 3] {
        let c = self.knee_centre_mm;
        [p_mm[0] - c[0], p_mm[1] - c[1], p_mm[2] - c[2]]
    }

    /// A knee-relative position back in CT LPS mm.
    pub fn absolute(&self, r_mm: [f64; 3]) -> [f64; 3] {
        let c = self.knee_centre_mm;
        [r_mm[0] + c[0], r_mm[1] + c[1], r_mm[2] + c[2]]
    }
}

/// Values that fell outside their field's range, by field name.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct OutOfRangeCounts {
    /// Count per field.
    pub by_field: BTreeMap<&'static str, u64>,
    /// The first offending value per field, for the QA report.
    pub first: BTreeMap<&'static str, f64>,
}

impl OutOfRangeCounts {
    /// Records one out-of-range value.
    pub fn record(&mut self, e: &OutOfRange) {
        *self.by_field.entry(e.field).or_default() += 1;
        self.first.entry(e.field).or_insert(e.value);
    }

    /// Total over all fields.
    pub fn total(&self) -> u64 {
        self.by_field.values().sum()
    }

    /// Adds `other`'s counts.
    pub fn merge(&mut self, other: &OutOfRangeCounts) {
        for (k, v) in &other.by_field {
            *self.by_field.entry(k).or_default() += v;
        }
        for (k, v) in &other.first {
            self.first.entry(k).or_insert(*v);
        }
    }
}

/// Appends tokens to a block, counting them.
#[derive(Debug, Default)]
pub struct TokenWriter {
    /// The text so far.
    pub text: String,
    /// Tokens written.
    pub tokens: usize,
    /// Values written as `<OOR>`.
    pub out_of_range: OutOfRangeCounts,
}

impl TokenWriter {
    /// A writer with room for `tokens` tokens.
    pub fn with_capacity(tokens: usize) -> TokenWriter {
        TokenWriter {
            text: String::with_capacity(tokens * 10),
            ..Default::default()
        }
    }

    /// Appends a keyword (or any whole token).
    pub fn keyword(&mut self, token: &str) {
        debug_assert!(token.starts_with('<') && token.ends_with('>'));
        self.text.push_str(token);
        self.tokens += 1;
    }

    /// Appends `x`'s bin token, or `<OOR>` (counted) when it is outside the field.
    pub fn value(&mut self, q: &Quantizer, x: f64) {
        match q.quantize(x) {
            Ok(b) => self.bin(q, b),
            Err(e) => {
                self.out_of_range.record(&e);
                self.keyword("<OOR>");
            }
        }
    }

    /// Appends the token of bin `b` of `q`.
    pub fn bin(&mut self, q: &Quantizer, b: u32) {
        // `<PREFIX_0042>` by hand: `write!` with a width costs several times more, and a
        // case writes millions of these.
        const MAX: usize = 10; // digits of u32::MAX
        let width = q.digits().min(MAX);
        let mut digits = [b'0'; MAX];
        let (mut n, mut first) = (b, MAX);
        loop {
            first -= 1;
            digits[first] = b'0' + (n % 10) as u8;
            n /= 10;
            if n == 0 {
                break;
            }
        }
        first = first.min(MAX - width);
        self.text.reserve(q.prefix.len() + MAX + 3);
        self.text.push('<');
        self.text.push_str(q.prefix);
        self.text.push('_');
        self.text
            .extend(digits[first..].iter().map(|&d| char::from(d)));
        self.text.push('>');
        self.tokens += 1;
    }

    /// Appends each of `xs` as a value of `q`.
    pub fn values(&mut self, q: &Quantizer, xs: &[f64]) {
        for &x in xs {
            self.value(q, x);
        }
    }
}

/// Splits token text into its `<…>` tokens with their byte offsets; ASCII whitespace between
/// tokens is skipped. An error names the offset of the first byte that is not part of a token.
pub fn split_tokens(text: &str) -> std::result::Result<Vec<(usize, &str)>, (usize, String)> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            c if c.is_ascii_whitespace() => i += 1,
            b'<' => {
                let Some(len) = b[i..].iter().position(|&c| c == b'>') else {
                    return Err((i, "a token opened with '<' is never closed with '>'".into()));
                };
                let tok = &text[i..=i + len];
                if tok[1..].contains('<') {
                    return Err((i, format!("{tok:?} is not a token")));
                }
                out.push((i, tok));
                i += len + 1;
            }
            _ => {
                let ch = text[i..].chars().next().unwrap_or('?');
                return Err((i, format!("{ch:?} outside a token (tokens are <…>)")));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tokenize::registry::quantizer;

    #[test]
    fn bin_tokens_are_the_registry_tokens() {
        for q in crate::tokenize::registry::QUANTIZERS.iter() {
            for b in [0, 1, 9, 10, 99, 100, 1000, q.bins / 2, q.bins - 1] {
                let b = b.min(q.bins - 1);
                let mut w = TokenWriter::default();
                w.bin(q, b);
                assert_eq!(w.text, q.token(b));
            }
        }
    }

    #[test]
    fn the_writer_bins_values_and_counts_out_of_range_ones() {
        let pos = quantizer("position_mm").unwrap();
        let mut w = TokenWriter::default();
        w.keyword("<MOVE>");
        w.values(pos, &[0.0, -128.0, 200.0]);
        assert_eq!(w.text, "<MOVE><POS_0512><POS_0000><OOR>");
        assert_eq!(w.tokens, 4);
        assert_eq!(w.out_of_range.total(), 1);
        assert_eq!(w.out_of_range.first["position_mm"], 200.0);
        assert_eq!(pos.token(512), "<POS_0512>");
    }

    #[test]
    fn splitting_reports_the_offset_of_stray_text() {
        let t = split_tokens("<A> <B>\n<C>").unwrap();
        assert_eq!(t, vec![(0, "<A>"), (4, "<B>"), (8, "<C>")]);
        assert_eq!(split_tokens("<A>x<B>").unwrap_err().0, 3);
        assert_eq!(split_tokens("<A><B").unwrap_err().0, 3);
        assert_eq!(split_tokens("<A<B>").unwrap_err().0, 0);
    }
}
