//! A decimal cell `-?D*.D+` of at most 16 bytes → `f64` in one 16-byte SSSE3 register: the
//! RTDE reader's hot path (24 such cells per row).
//!
//! Built only where SSSE3 is enabled at compile time (the repository's `.cargo/config.toml`
//! sets x86-64-v2); `safe_arch` exposes the instructions as safe functions under that `cfg`,
//! so no `unsafe` is needed. Other builds use the scalar SWAR path in `rtde.rs`.
//!
//! One cell: classify its 16 bytes (digits, the point, a leading `-`) with three compares,
//! gather the digits right-aligned with `pshufb` (a mask per length and point position), and
//! sum them with `pmaddubsw` / `pmaddwd` into two 8-digit halves. Every step depends only on
//! the cell's bounds, not on a scan, so the cells of a row overlap in the CPU.

use safe_arch::{
    bitandnot_m128i, cmp_eq_mask_i8_m128i, get_i64_from_m128i_s, load_unaligned_m128i, m128i,
    min_u8_m128i, move_mask_i8_m128i, mul_i16_horizontal_add_m128i,
    mul_u8i8_add_horizontal_saturating_m128i, pack_i32_to_i16_m128i, set_splat_i8_m128i,
    shuffle_av_i8z_all_m128i, sub_i8_m128i,
};

/// `pshufb` masks by cell length (0..=16) and point position (0..16): output lane `15 - j`
/// takes the `j`-th digit from the end (the point skipped); unused lanes are zeroed (0x80).
static GATHER: [[[u8; 16]; 16]; 17] = gather_masks();

const fn gather_masks() -> [[[u8; 16]; 16]; 17] {
    let mut t = [[[0x80u8; 16]; 16]; 17];
    let mut len = 0;
    while len <= 16 {
        let mut dot = 0;
        while dot < 16 {
            let mut j = 0;
            let mut pos = len;
            while pos > 0 {
                pos -= 1;
                if pos != dot {
                    t[len][dot][15 - j] = pos as u8;
                    j += 1;
                }
            }
            dot += 1;
        }
        len += 1;
    }
    t
}

/// ±10^k for k ≤ 15 (`[positive, negative]`): exact, so `m / 10^k` is correctly rounded for
/// m ≤ 2^53. Dividing by −10^k gives the sign with no extra step, `-0.0` included.
const DIVISORS: [[f64; 16]; 2] = {
    let mut t = [[1.0; 16]; 2];
    let mut k = 1;
    while k < 16 {
        t[0][k] = t[0][k - 1] * 10.0;
        k += 1;
    }
    k = 0;
    while k < 16 {
        t[1][k] = -t[0][k];
        k += 1;
    }
    t
};

/// The cell `b[s..e]` (`e`: its delimiter or the line end) as `f64`, when it is `-?D*.D+`
/// with at least one integer digit or a sign, at most 16 bytes, and 16 bytes of `b` are
/// readable from `s`; `None` otherwise (the caller's general path decides).
///
/// At most 15 digits, so the mantissa `m < 10^15 < 2^53` is exact and `m / 10^n` correctly
/// rounded: bit-identical to `str::parse::<f64>`. A `-` is a leading zero digit here and
/// the divisor's sign.
#[inline(always)]
pub(super) fn float_cell(b: &[u8], s: usize, e: usize) -> Option<f64> {
    let len = e.wrapping_sub(s);
    if len.wrapping_sub(3) > 13 {
        return None;
    }
    let bytes: &[u8; 16] = b.get(s..s.checked_add(16)?)?.try_into().ok()?;
    let v = load_unaligned_m128i(bytes);
    let minus = cmp_eq_mask_i8_m128i(v, set_splat_i8_m128i(b'-' as i8));
    let points = move_mask_i8_m128i(cmp_eq_mask_i8_m128i(v, set_splat_i8_m128i(b'.' as i8)));
    let d = sub_i8_m128i(v, set_splat_i8_m128i(b'0' as i8));
    // A digit is a byte with `b - '0'` (wrapping) ≤ 9.
    let digits = move_mask_i8_m128i(cmp_eq_mask_i8_m128i(
        min_u8_m128i(d, set_splat_i8_m128i(9)),
        d,
    ));
    let neg = move_mask_i8_m128i(minus) & 1;
    let cell = (1i32 << len) - 1;
    let point = points & cell;
    let dot = point.trailing_zeros() as usize;
    // Every byte a digit but one point (not first, not last) and a leading '-'.
    if (digits | point | neg) & cell != cell
        || point & point.wrapping_sub(1) != 0
        || dot == 0
        || dot + 2 > len
    {
        return None;
    }
    // `len ≤ 16` and `dot < len - 1` were checked; the masks keep the indices visibly in
    // bounds (no check is compiled).
    let mask = load_unaligned_m128i(&GATHER[len.min(16)][dot & 15]);
    let g = shuffle_av_i8z_all_m128i(bitandnot_m128i(minus, d), mask);
    // Digit pairs, then groups of 4, then of 8: [high 8 digits, low 8 digits, …].
    let p2 = mul_u8i8_add_horizontal_saturating_m128i(
        g,
        m128i::from([10i8, 1, 10, 1, 10, 1, 10, 1, 10, 1, 10, 1, 10, 1, 10, 1]),
    );
    let p4 = mul_i16_horizontal_add_m128i(p2, m128i::from([100i16, 1, 100, 1, 100, 1, 100, 1]));
    let p4 = pack_i32_to_i16_m128i(p4, p4);
    let p8 = mul_i16_horizontal_add_m128i(
        p4,
        m128i::from([10_000i16, 1, 10_000, 1, 10_000, 1, 10_000, 1]),
    );
    let halves = get_i64_from_m128i_s(p8) as u64;
    let m = (halves & 0xFFFF_FFFF) * 100_000_000 + (halves >> 32);
    Some((m as i64) as f64 / DIVISORS[(neg & 1) as usize][(len - 1 - dot) & 15])
}

#[cfg(test)]
mod tests {
    use super::float_cell;

    /// The cell `c` followed by a delimiter and padding (16 bytes readable from its start).
    fn parse(c: &str) -> Option<f64> {
        let text = format!("{c} 1.5{}", " ".repeat(20));
        float_cell(text.as_bytes(), 0, c.len())
    }

    #[test]
    fn shapes_taken_and_refused() {
        for (c, want) in [
            ("0.0113589", 0.0113589),
            ("-1.9382951", -1.9382951),
            ("28.6691823", 28.6691823),
            ("-.5", -0.5),
            ("1234567.12345678", 1234567.12345678),
            ("0.00000000000001", 1e-14),
            ("-999999999999.99", -999999999999.99),
        ] {
            assert_eq!(parse(c).map(f64::to_bits), Some(f64::to_bits(want)), "{c}");
        }
        assert_eq!(
            parse("-0.0000000").map(f64::to_bits),
            Some((-0.0f64).to_bits())
        );
        // Not this path's shape: the caller's general path decides.
        for c in [
            "1.",
            ".5",
            "+1.5",
            "1",
            "1.2.3",
            "1-2.5",
            "--1.5",
            "1e5",
            "1.5e3",
            "1.5 ",
            " 1.5",
            "12345678901234.56",
            "-1234567.12345678",
            "1,5",
            "",
            "-",
            ".",
        ] {
            assert_eq!(parse(c), None, "{c:?}");
        }
        // Fewer than 16 bytes readable from the start: refused, not read past the end.
        assert_eq!(float_cell(b"1.25", 0, 4), None);
    }

    #[test]
    fn random_cells_match_std_bit_for_bit() {
        let mut rng = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = move || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        let mut taken = 0;
        for _ in 0..300_000 {
            let mut c = String::new();
            match next() % 3 {
                0 => c.push('-'),
                1 if next() % 8 == 0 => c.push(['+', 'x', '.'][(next() % 3) as usize]),
                _ => {}
            }
            for _ in 0..next() % 9 {
                c.push((b'0' + (next() % 10) as u8) as char);
            }
            if next() % 16 != 0 {
                c.push('.');
            }
            for _ in 0..next() % 12 {
                c.push((b'0' + (next() % 10) as u8) as char);
            }
            match parse(&c) {
                Some(v) => {
                    taken += 1;
                    let want: f64 = c.parse().unwrap_or_else(|_| panic!("{c:?} taken, not std"));
                    assert_eq!(v.to_bits(), want.to_bits(), "{c:?}");
                    // The scalar path agrees wherever it takes the cell.
                    let text = format!("{c} {}", " ".repeat(20));
                    if let Some(s) = crate::ingest::rtde::float_cell(text.as_bytes(), 0, c.len()) {
                        assert_eq!(s.to_bits(), v.to_bits(), "{c:?}");
                    }
                }
                None => {
                    let body = c.strip_prefix('-').unwrap_or(&c);
                    let shape = c.len() <= 16
                        && !c.starts_with('.')
                        && body.matches('.').count() == 1
                        && !body.ends_with('.')
                        && body.bytes().all(|b| b == b'.' || b.is_ascii_digit());
                    assert!(!shape, "{c:?} has the shape but was refused");
                }
            }
        }
        assert!(taken > 100_000, "{taken}");
    }
}
