//! Oblique multi-planar reformatting (MPR): a planar grid of pixels placed anywhere in patient
//! space (LPS, mm), sampled from a [`Volume`] by trilinear interpolation, then windowed to
//! 8-bit grey for PNG views.
//!
//! Conventions:
//! - A slice is `height` rows of `width` pixels, row-major; pixel `(x, y)` is column `x`, row
//!   `y` (row 0 is the top of the image) and its centre is
//!   `origin + x·spacing·u + y·spacing·v` in LPS.
//! - `(u, v, normal)` is a right-handed orthonormal frame: `u × v = normal`.
//! - Sampling extent: a pixel is inside the volume when its continuous voxel index lies in
//!   `[-0.5, n - 0.5]` on every axis (the voxels' full physical extent, bounds included, as
//!   ITK/SimpleITK do). In the border half-voxel beyond the outermost voxel centres the index is
//!   clamped to `[0, n - 1]`, i.e. the edge voxels are replicated; elsewhere the value is the
//!   exact trilinear blend of the 8 neighbouring voxel centres. Pixels outside get the caller's
//!   `outside` value (e.g. -1024 HU for CT).
//!
//! Speed: the index → LPS affine is inverted once per slice, so a pixel's continuous index is
//! `row_base + x·du` (one multiply-add per axis, no matrix product), the in-extent column range
//! of each row is found analytically so the inner loop has no extent test (the clamp keeps
//! every neighbour index in range, so the slice indexing checks never fail), and bands of
//! rows run in parallel with rayon, sampled in small column blocks for cache reuse.

use nalgebra::{Matrix4, Vector3, Vector4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geom::VolumeGeometry;
use crate::ingest::case::PlannedPlane;
use crate::ingest::volume::Volume;

/// Where a resliced image lies in patient space: the record stored with every view.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SliceGeometry {
    /// Pixels per row (columns).
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Pixel pitch along both `u` and `v`, mm.
    pub spacing_mm: f64,
    /// Centre of pixel `(0, 0)` (top-left), LPS mm.
    pub origin_lps_mm: [f64; 3],
    /// Unit direction of increasing column index `x`, LPS.
    pub u_lps: [f64; 3],
    /// Unit direction of increasing row index `y`, LPS.
    pub v_lps: [f64; 3],
    /// Unit slice normal `u × v`, LPS.
    pub normal_lps: [f64; 3],
}

impl SliceGeometry {
    /// A `width × height` slice at `offset_mm` along the plane's normal from `plane`, centred on
    /// the plane's entry point (projected onto the plane), `u` = cut direction, `v` = normal × u.
    ///
    /// The normal is normalised (and the plane offset with it) and the cut direction made
    /// exactly perpendicular to it (its in-plane part, normalised), so the frame is orthonormal
    /// even for rounded plan values. With `n` the unit normal and `d` the plane's offset for
    /// it, the slice centre (between pixels for even sizes) is
    /// `entry − (n·entry − d)·n + offset_mm·n`. Refuses an empty size, a non-positive spacing,
    /// non-finite values, a zero normal and a cut direction (anti)parallel to the normal.
    pub fn on_plane(
        plane: &PlannedPlane,
        offset_mm: f64,
        width: usize,
        height: usize,
        spacing_mm: f64,
    ) -> Result<SliceGeometry> {
        let bad = |what: String| Error::Config(format!("plane {}: {what}", plane.id));
        if width == 0 || height == 0 {
            return Err(bad(format!("slice size {width}×{height} is empty")));
        }
        if !(spacing_mm.is_finite() && spacing_mm > 0.0) {
            return Err(bad(format!(
                "slice spacing {spacing_mm} mm is not positive"
            )));
        }
        let finite = |a: &[f64; 3]| a.iter().all(|v| v.is_finite());
        if !(finite(&plane.normal)
            && finite(&plane.entry_mm)
            && finite(&plane.cut_direction)
            && plane.offset_mm.is_finite()
            && offset_mm.is_finite())
        {
            return Err(bad(
                "normal, offset, entry or cut direction is not finite".into()
            ));
        }
        let n = Vector3::from(plane.normal);
        let n_len = n.norm();
        if n_len < 1e-9 {
            return Err(bad("normal is zero".into()));
        }
        let n = n / n_len;
        // The plane is {normal·x = offset_mm}; with the normal scaled to unit, so is the offset.
        let plane_offset = plane.offset_mm / n_len;
        let c = Vector3::from(plane.cut_direction);
        let in_plane = c - n * c.dot(&n);
        if in_plane.norm() < 1e-6 * c.norm().max(1.0) || in_plane.norm() < 1e-9 {
            return Err(bad("cut direction is zero or parallel to the normal".into()));
        }
        let u = in_plane.normalize();
        let v = n.cross(&u);
        let entry = Vector3::from(plane.entry_mm);
        let centre = entry - n * (n.dot(&entry) - plane_offset) + n * offset_mm;
        let half_w = (width - 1) as f64 / 2.0 * spacing_mm;
        let half_h = (height - 1) as f64 / 2.0 * spacing_mm;
        let origin = centre - u * half_w - v * half_h;
        Ok(SliceGeometry {
            width,
            height,
            spacing_mm,
            origin_lps_mm: origin.into(),
            u_lps: u.into(),
            v_lps: v.into(),
            normal_lps: n.into(),
        })
    }

    /// Pixel → LPS (mm) affine: `(x, y, w, 1)` ↦ `origin + x·spacing·u + y·spacing·v + w·normal`
    /// (columns `spacing·u`, `spacing·v`, the unit normal, the origin), so `w` is mm off-slice.
    pub fn lps_from_pixel(&self) -> Matrix4<f64> {
        let s = self.spacing_mm;
        let mut m = Matrix4::identity();
        for r in 0..3 {
            m[(r, 0)] = self.u_lps[r] * s;
            m[(r, 1)] = self.v_lps[r] * s;
            m[(r, 2)] = self.normal_lps[r];
            m[(r, 3)] = self.origin_lps_mm[r];
        }
        m
    }

    /// LPS point (mm) of the (possibly fractional) pixel position `(x, y)`.
    pub fn pixel_to_lps(&self, x: f64, y: f64) -> [f64; 3] {
        let s = self.spacing_mm;
        std::array::from_fn(|r| {
            self.origin_lps_mm[r] + x * s * self.u_lps[r] + y * s * self.v_lps[r]
        })
    }
}

/// Continuous voxel index of pixel `(x, y)` = `base + x·du + y·dv`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct IndexMap {
    base: [f64; 3],
    du: [f64; 3],
    dv: [f64; 3],
}

impl IndexMap {
    /// `None` when the volume affine is singular or not finite.
    fn new(geometry: &VolumeGeometry, g: &SliceGeometry) -> Option<IndexMap> {
        let a = geometry.lps_from_index.try_inverse()?;
        if a.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let s = g.spacing_mm;
        let o = Vector4::new(
            g.origin_lps_mm[0],
            g.origin_lps_mm[1],
            g.origin_lps_mm[2],
            1.0,
        );
        let u = Vector4::new(g.u_lps[0] * s, g.u_lps[1] * s, g.u_lps[2] * s, 0.0);
        let v = Vector4::new(g.v_lps[0] * s, g.v_lps[1] * s, g.v_lps[2] * s, 0.0);
        let (b, du, dv) = (a * o, a * u, a * v);
        Some(IndexMap {
            base: [b.x, b.y, b.z],
            du: [du.x, du.y, du.z],
            dv: [dv.x, dv.y, dv.z],
        })
    }
}

/// The voxel grid as the inner loop sees it.
struct Grid<'a> {
    voxels: &'a [f32],
    /// Inside when `-0.5 ≤ c ≤ hi` on every axis (`hi = n − 0.5`).
    hi: [f64; 3],
    /// Clamp bound of the continuous index, `n − 1`.
    cmax: [f64; 3],
    /// Largest lower-neighbour index, `max(n − 2, 0)`.
    imax: [usize; 3],
    /// Linear strides of `j` and `k` (`i` has stride 1).
    sy: usize,
    sz: usize,
    /// Linear offset to the upper neighbour along each axis (0 for a 1-voxel axis).
    step: [usize; 3],
}

impl<'a> Grid<'a> {
    fn new(voxels: &'a [f32], dims: [usize; 3]) -> Grid<'a> {
        let strides = [1, dims[0], dims[0] * dims[1]];
        Grid {
            voxels,
            hi: dims.map(|n| n as f64 - 0.5),
            cmax: dims.map(|n| n as f64 - 1.0),
            imax: dims.map(|n| n.saturating_sub(2)),
            sy: strides[1],
            sz: strides[2],
            step: std::array::from_fn(|a| if dims[a] > 1 { strides[a] } else { 0 }),
        }
    }

    #[inline(always)]
    fn inside(&self, c: [f64; 3]) -> bool {
        (0..3).all(|a| c[a] >= -0.5 && c[a] <= self.hi[a])
    }

    /// Trilinear value at continuous index `c` (clamped to the voxel-centre hull).
    #[inline(always)]
    fn sample(&self, c: [f64; 3]) -> f32 {
        // Clamped to [0, n − 1], so truncation is floor and every index below is in range.
        let ci = c[0].max(0.0).min(self.cmax[0]);
        let cj = c[1].max(0.0).min(self.cmax[1]);
        let ck = c[2].max(0.0).min(self.cmax[2]);
        let i = (ci as usize).min(self.imax[0]);
        let j = (cj as usize).min(self.imax[1]);
        let k = (ck as usize).min(self.imax[2]);
        let fi = (ci - i as f64) as f32;
        let fj = (cj - j as f64) as f32;
        let fk = (ck - k as f64) as f32;
        let [ox, oy, oz] = self.step;
        let l = i + j * self.sy + k * self.sz;
        let vx = self.voxels;
        let c000 = vx[l];
        let c100 = vx[l + ox];
        let c010 = vx[l + oy];
        let c110 = vx[l + oy + ox];
        let c001 = vx[l + oz];
        let c101 = vx[l + oz + ox];
        let c011 = vx[l + oz + oy];
        let c111 = vx[l + oz + oy + ox];
        let c00 = c000 + fi * (c100 - c000);
        let c10 = c010 + fi * (c110 - c010);
        let c01 = c001 + fi * (c101 - c001);
        let c11 = c011 + fi * (c111 - c011);
        let c0 = c00 + fj * (c10 - c00);
        let c1 = c01 + fj * (c11 - c01);
        c0 + fk * (c1 - c0)
    }

    /// Columns `[start, end)` of a row whose pixels are inside, `r + x·d` being the index of
    /// column `x`; computed analytically, then settled on the exact predicate at both ends.
    fn inside_columns(&self, r: [f64; 3], d: [f64; 3], width: usize) -> (usize, usize) {
        let at = |x: usize| -> [f64; 3] { std::array::from_fn(|a| r[a] + x as f64 * d[a]) };
        let (mut t0, mut t1) = (0.0f64, (width - 1) as f64);
        for a in 0..3 {
            if d[a] == 0.0 {
                if r[a] < -0.5 || r[a] > self.hi[a] || r[a].is_nan() {
                    return (0, 0);
                }
            } else {
                let p = (-0.5 - r[a]) / d[a];
                let q = (self.hi[a] - r[a]) / d[a];
                t0 = t0.max(p.min(q));
                t1 = t1.min(p.max(q));
            }
        }
        if t0 > t1 {
            return (0, 0);
        }
        // Both within [0, width − 1] here, so the casts are exact-range conversions.
        let mut start = t0.ceil() as usize;
        let mut end = (t1.floor() as usize + 1).min(width);
        // Rounding can put either end one column off the predicate; walk to agree with it.
        while start < end && !self.inside(at(start)) {
            start += 1;
        }
        while start > 0 && start <= end && self.inside(at(start - 1)) {
            start -= 1;
        }
        while end > start && !self.inside(at(end - 1)) {
            end -= 1;
        }
        while end < width && end >= start && self.inside(at(end)) {
            end += 1;
        }
        if start >= end { (0, 0) } else { (start, end) }
    }

    /// Samples columns `start..start + out.len()` of the row whose column 0 has index `r`.
    #[inline(always)]
    fn span(&self, r: [f64; 3], d: [f64; 3], start: usize, out: &mut [f32]) {
        let mut xf = start as f64;
        for o in out {
            *o = self.sample([r[0] + xf * d[0], r[1] + xf * d[1], r[2] + xf * d[2]]);
            xf += 1.0;
        }
    }

    /// Rows `y0..` of the slice into `band` (whole rows): outside runs filled, then the inside
    /// runs sampled in blocks of [`BLOCK`] columns across all the band's rows, so that
    /// neighbouring rows reuse the cache lines and pages a block has just brought in (a gain
    /// only where neither slice axis runs along `i`, e.g. sagittal slices: ~19 → ~24 Mpx/s on
    /// one thread; other orientations are unchanged).
    fn band(&self, map: &IndexMap, y0: usize, width: usize, band: &mut [f32], outside: f32) {
        let mut rows = [([0.0; 3], 0usize, 0usize); BAND];
        for (r, (row, slot)) in band.chunks_mut(width).zip(&mut rows).enumerate() {
            let yf = (y0 + r) as f64;
            let base: [f64; 3] = std::array::from_fn(|a| map.base[a] + yf * map.dv[a]);
            let (start, end) = self.inside_columns(base, map.du, width);
            row[..start].fill(outside);
            row[end..].fill(outside);
            *slot = (base, start, end);
        }
        for x0 in (0..width).step_by(BLOCK) {
            let x1 = (x0 + BLOCK).min(width);
            for (row, &(base, start, end)) in band.chunks_mut(width).zip(&rows) {
                let (s, e) = (start.max(x0), end.min(x1));
                if s < e {
                    self.span(base, map.du, s, &mut row[s..e]);
                }
            }
        }
    }
}

/// Rows per parallel task (and per cache block).
const BAND: usize = 16;
/// Columns per cache block.
const BLOCK: usize = 16;

/// Samples `volume` on slice `g` by trilinear interpolation: `g.height × g.width` values,
/// row-major; pixels outside the volume's extent (see the module notes) get `outside`.
///
/// Every pixel is `outside` when the volume's affine is not invertible. Panics when
/// `volume.voxels` does not hold `dims[0]·dims[1]·dims[2]` values.
pub fn reslice(volume: &Volume, g: &SliceGeometry, outside: f32) -> Vec<f32> {
    let dims = volume.geometry.dims;
    assert_eq!(
        volume.voxels.len(),
        dims[0] * dims[1] * dims[2],
        "volume holds {} voxels, its dimensions {dims:?} say otherwise",
        volume.voxels.len()
    );
    let mut out = vec![outside; g.width * g.height];
    if g.width == 0 || volume.voxels.is_empty() {
        return out;
    }
    let Some(map) = IndexMap::new(&volume.geometry, g) else {
        return out;
    };
    let grid = Grid::new(&volume.voxels, dims);
    out.par_chunks_mut(g.width * BAND)
        .enumerate()
        .for_each(|(b, band)| grid.band(&map, b * BAND, g.width, band, outside));
    out
}

/// DICOM linear VOI window (PS3.3 C.11.2.1.2.1) to 0–255, rounded to nearest, clamped.
///
/// `x ≤ c − ½ − (w − 1)/2` → 0, `x > c − ½ + (w − 1)/2` → 255, else
/// `((x − (c − ½))/(w − 1) + ½)·255`. A width below 1 is taken as 1 (a threshold at
/// `c − ½`, as the standard requires `w ≥ 1`); NaN values map to 0.
pub fn window_to_u8(values: &[f32], center: f32, width: f32) -> Vec<u8> {
    let c = f64::from(center) - 0.5;
    let w1 = (f64::from(width) - 1.0).max(0.0);
    let (lo, hi) = (c - w1 / 2.0, c + w1 / 2.0);
    values
        .iter()
        .map(|&v| {
            let x = f64::from(v);
            if x.is_nan() || x <= lo {
                0
            } else if x > hi {
                255
            } else {
                // Here w1 > 0 (else lo = hi and one branch above was taken), y ∈ [0, 255].
                let y = ((x - c) / w1 + 0.5) * 255.0;
                (y + 0.5) as u8
            }
        })
        .collect()
}

/// Times a 512×512 oblique reslice of a synthetic 512×512×300 `f32` CT (best of 20, on all
/// rayon threads and on one) and returns the figures in Mpx/s.
pub fn bench_reslice() -> String {
    let volume = bench_volume();
    let n = Vector3::new(0.3, -0.45, 0.84);
    let t = time_reslice(&volume, n, Vector3::new(0.0, 1.0, 0.0), 20);
    format!(
        "reslice 512×512 oblique (0.5 mm, {:.0}% inside) of a 512×512×300 f32 volume: \
         best of 20 {:.2} ms = {:.1} Mpx/s on {} threads, {:.2} ms = {:.1} Mpx/s on 1",
        t.inside * 100.0,
        t.best_all_s * 1e3,
        mpx(t.best_all_s),
        t.threads,
        t.best_one_s * 1e3,
        mpx(t.best_one_s),
    )
}

/// Megapixels per second of one 512×512 slice in `seconds`.
fn mpx(seconds: f64) -> f64 {
    512.0 * 512.0 / seconds / 1e6
}

/// A 512×512×300 CT-like volume (0.7 × 0.7 × 1 mm) of deterministic hashed values.
fn bench_volume() -> Volume {
    let dims = [512usize, 512, 300];
    let geometry = VolumeGeometry::axis_aligned(dims, [0.7, 0.7, 1.0], [-179.0, -179.0, -450.0]);
    let mut voxels = vec![0.0f32; dims[0] * dims[1] * dims[2]];
    voxels
        .par_chunks_mut(dims[0] * dims[1])
        .enumerate()
        .for_each(|(k, slab)| {
            for (n, v) in slab.iter_mut().enumerate() {
                let (i, j) = (n % dims[0], n / dims[0]);
                // Deterministic, non-constant content: a hashed lattice in −1024..1023 HU.
                let h = (i as u32).wrapping_mul(73_856_093)
                    ^ (j as u32).wrapping_mul(19_349_663)
                    ^ (k as u32).wrapping_mul(83_492_791);
                *v = (h % 2048) as f32 - 1024.0;
            }
        });
    Volume {
        geometry,
        voxels,
        modality: crate::ingest::volume::Modality::Ct,
        provenance: crate::ingest::volume::Provenance {
            format: crate::ingest::volume::VolumeFormat::Nifti1,
            sources: Vec::new(),
            series_uid: None,
            transfer_syntax: None,
            warnings: Vec::new(),
            skipped: Vec::new(),
        },
    }
}

/// Best times of a reslice.
struct Timing {
    best_all_s: f64,
    best_one_s: f64,
    threads: usize,
    inside: f64,
}

/// Best of `runs` 512×512 reslices at 0.5 mm through the volume centre, normal `n`, columns
/// along the in-plane part of `cut`, on all rayon threads and on one (outputs must agree).
fn time_reslice(volume: &Volume, n: Vector3<f64>, cut: Vector3<f64>, runs: usize) -> Timing {
    use std::time::Instant;
    let d = volume.dims();
    let centre = volume.geometry.index_to_lps([
        (d[0] - 1) as f64 / 2.0,
        (d[1] - 1) as f64 / 2.0,
        (d[2] - 1) as f64 / 2.0,
    ]);
    let n = n.normalize();
    let plane = PlannedPlane {
        id: "bench".into(),
        bone: crate::ingest::case::Bone::Femur,
        normal: n.into(),
        offset_mm: n.dot(&centre.coords),
        resection_mm: 0.0,
        cut_depth_mm: 0.0,
        entry_mm: centre.coords.into(),
        cut_direction: cut.into(),
        window: None,
    };
    let g = SliceGeometry::on_plane(&plane, 0.0, 512, 512, 0.5).expect("bench plane is valid");
    let time = || {
        let mut best = f64::INFINITY;
        let mut out = Vec::new();
        for _ in 0..runs {
            let t = Instant::now();
            out = reslice(volume, &g, -1024.0);
            best = best.min(t.elapsed().as_secs_f64());
        }
        assert_eq!(out.len(), 512 * 512);
        (best, out)
    };
    let (best_all_s, out_all) = time();
    let (best_one_s, out_one) = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map(|pool| pool.install(time))
        .unwrap_or_else(|_| time());
    assert!(
        out_all
            .iter()
            .zip(&out_one)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "parallel and serial reslices differ"
    );
    let inside = out_all.iter().filter(|&&v| v != -1024.0).count() as f64 / (512.0 * 512.0);
    Timing {
        best_all_s,
        best_one_s,
        threads: rayon::current_num_threads(),
        inside,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::case::Bone;
    use crate::ingest::volume::{Modality, Provenance, VolumeFormat};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn volume(geometry: VolumeGeometry, voxels: Vec<f32>) -> Volume {
        Volume {
            geometry,
            voxels,
            modality: Modality::Unknown,
            provenance: Provenance {
                format: VolumeFormat::Nifti1,
                sources: Vec::new(),
                series_uid: None,
                transfer_syntax: None,
                warnings: Vec::new(),
                skipped: Vec::new(),
            },
        }
    }

    fn plane(normal: [f64; 3], through: [f64; 3], cut: [f64; 3]) -> PlannedPlane {
        let n = Vector3::from(normal);
        PlannedPlane {
            id: "test".into(),
            bone: Bone::Femur,
            normal,
            offset_mm: n.dot(&Vector3::from(through)),
            resection_mm: 9.0,
            cut_depth_mm: 40.0,
            entry_mm: through,
            cut_direction: cut,
            window: None,
        }
    }

    /// Integer-valued voxels, so an exact-grid reslice must reproduce them bit for bit.
    fn integer_volume(geometry: VolumeGeometry) -> Volume {
        let [nx, ny, nz] = geometry.dims;
        let mut v = Vec::with_capacity(nx * ny * nz);
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    v.push(((i * 31 + j * 17 + k * 7 + i * j * k) % 97) as f32 - 40.0);
                }
            }
        }
        volume(geometry, v)
    }

    /// Per-pixel reference: matrix products, floor, explicit clamps, f64 arithmetic.
    fn reference(volume: &Volume, g: &SliceGeometry, outside: f32) -> Vec<f32> {
        let a = volume.lps_from_index().try_inverse().unwrap();
        let m = g.lps_from_pixel();
        let d = volume.dims();
        let mut out = Vec::new();
        for y in 0..g.height {
            for x in 0..g.width {
                let c = a * (m * Vector4::new(x as f64, y as f64, 0.0, 1.0));
                let c = [c.x, c.y, c.z];
                if (0..3).any(|k| c[k] < -0.5 || c[k] > d[k] as f64 - 0.5) {
                    out.push(outside);
                    continue;
                }
                let mut lo = [0usize; 3];
                let mut hi = [0usize; 3];
                let mut f = [0.0f64; 3];
                for k in 0..3 {
                    let ck = c[k].clamp(0.0, d[k] as f64 - 1.0);
                    lo[k] = (ck.floor() as usize).min(d[k].saturating_sub(2));
                    hi[k] = (lo[k] + 1).min(d[k] - 1);
                    f[k] = ck - lo[k] as f64;
                }
                let mut acc = 0.0f64;
                for corner in 0..8 {
                    let pick = |k: usize| corner >> k & 1 == 1;
                    let idx: [usize; 3] =
                        std::array::from_fn(|k| if pick(k) { hi[k] } else { lo[k] });
                    let w: f64 = (0..3)
                        .map(|k| if pick(k) { f[k] } else { 1.0 - f[k] })
                        .product();
                    acc += w * f64::from(volume.at(idx[0], idx[1], idx[2]));
                }
                out.push(acc as f32);
            }
        }
        out
    }

    fn assert_matches_reference(volume: &Volume, g: &SliceGeometry, tol: f32) -> usize {
        let fast = reslice(volume, g, f32::MIN);
        let slow = reference(volume, g, f32::MIN);
        assert_eq!(fast.len(), g.width * g.height);
        let mut inside = 0;
        for (n, (a, b)) in fast.iter().zip(&slow).enumerate() {
            assert_eq!(
                *a == f32::MIN,
                *b == f32::MIN,
                "pixel {n}: fast {a}, reference {b} disagree on inside"
            );
            if *a != f32::MIN {
                inside += 1;
                assert!((a - b).abs() <= tol, "pixel {n}: fast {a}, reference {b}");
            }
        }
        inside
    }

    /// Unit vector in a random direction.
    fn random_unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
        loop {
            let v = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            if (0.1..1.0).contains(&v.norm()) {
                return v.normalize();
            }
        }
    }

    /// A random oblique plane through `through`, with a random in-plane cut direction.
    fn random_plane(rng: &mut ChaCha8Rng, through: Vector3<f64>) -> PlannedPlane {
        let n = random_unit(rng);
        let c = random_unit(rng);
        let c = (c - n * c.dot(&n)).normalize();
        plane(n.into(), through.into(), c.into())
    }

    /// A permuted, flipped, rotated, anisotropic affine: i along ≈P, j along ≈−S, k along ≈L.
    fn oblique_geometry(dims: [usize; 3]) -> VolumeGeometry {
        let rot = crate::geom::rotation_deg(Vector3::new(0.3, -0.5, 0.8), 23.0).to_homogeneous();
        let mut m = Matrix4::zeros();
        let cols = [
            Vector3::new(0.0, 0.9, 0.0),
            Vector3::new(0.0, 0.0, -1.3),
            Vector3::new(2.1, 0.0, 0.0),
        ];
        for (c, col) in cols.iter().enumerate() {
            let r = rot.fixed_view::<3, 3>(0, 0) * col;
            for row in 0..3 {
                m[(row, c)] = r[row];
            }
        }
        m[(0, 3)] = -37.5;
        m[(1, 3)] = 12.25;
        m[(2, 3)] = -410.0;
        m[(3, 3)] = 1.0;
        VolumeGeometry {
            dims,
            lps_from_index: m,
        }
    }

    #[test]
    fn axis_aligned_slice_through_voxel_centres_is_the_volume_slice() {
        // Anisotropic in k: axial slices (normal +z LPS, u = +x, v = +y) at every k.
        let geo = VolumeGeometry::axis_aligned([7, 6, 5], [0.8, 0.8, 1.5], [-3.1, 7.7, -400.3]);
        let vol = integer_volume(geo.clone());
        for k in 0..5 {
            let centre = geo.index_to_lps([3.0, 2.5, k as f64]);
            let p = plane([0.0, 0.0, 1.0], centre.coords.into(), [1.0, 0.0, 0.0]);
            let g = SliceGeometry::on_plane(&p, 0.0, 7, 6, 0.8).unwrap();
            let out = reslice(&vol, &g, f32::NAN);
            for y in 0..6 {
                for x in 0..7 {
                    assert_eq!(out[y * 7 + x], vol.at(x, y, k), "k {k}, pixel ({x}, {y})");
                }
            }
        }
        // Isotropic: slices normal to each index axis, with u, v along the other two.
        let geo = VolumeGeometry::axis_aligned([6, 5, 4], [0.9; 3], [12.0, -4.5, -300.0]);
        let vol = integer_volume(geo.clone());
        let d = geo.dims;
        for axis in 0..3 {
            let (ua, va) = ((axis + 1) % 3, (axis + 2) % 3);
            for s in 0..d[axis] {
                let mut mid = [0.0; 3];
                mid[axis] = s as f64;
                mid[ua] = (d[ua] - 1) as f64 / 2.0;
                mid[va] = (d[va] - 1) as f64 / 2.0;
                let mut n = [0.0; 3];
                n[axis] = 1.0;
                let mut cut = [0.0; 3];
                cut[ua] = 1.0;
                let p = plane(n, geo.index_to_lps(mid).coords.into(), cut);
                let g = SliceGeometry::on_plane(&p, 0.0, d[ua], d[va], 0.9).unwrap();
                let out = reslice(&vol, &g, f32::NAN);
                for y in 0..d[va] {
                    for x in 0..d[ua] {
                        let mut ijk = [0; 3];
                        ijk[axis] = s;
                        ijk[ua] = x;
                        ijk[va] = y;
                        let want = vol.at(ijk[0], ijk[1], ijk[2]);
                        assert_eq!(out[y * d[ua] + x], want, "axis {axis} slice {s} ({x}, {y})");
                    }
                }
            }
        }
    }

    #[test]
    fn linear_volume_is_reproduced_on_random_oblique_planes() {
        let dims = [20, 17, 13];
        let geo = oblique_geometry(dims);
        let (a, b, c, d0) = (0.7, -1.9, 1.3, 25.0);
        let mut vox = Vec::new();
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = geo.index_to_lps([i as f64, j as f64, k as f64]);
                    vox.push((a * p.x + b * p.y + c * p.z + d0) as f32);
                }
            }
        }
        let vol = volume(geo.clone(), vox);
        let inv = geo.lps_from_index.try_inverse().unwrap();
        let centre = geo.index_to_lps([9.5, 8.0, 6.0]).coords;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut checked = 0;
        for _ in 0..25 {
            let shift = random_unit(&mut rng) * rng.random_range(0.0..4.0);
            let p = random_plane(&mut rng, centre + shift);
            for offset in [-3.0, 0.0, 2.5] {
                let g = SliceGeometry::on_plane(&p, offset, 41, 37, 0.7).unwrap();
                let out = reslice(&vol, &g, f32::NAN);
                for y in 0..g.height {
                    for x in 0..g.width {
                        let q = g.pixel_to_lps(x as f64, y as f64);
                        let ci = inv * Vector4::new(q[0], q[1], q[2], 1.0);
                        // Strictly inside the voxel-centre hull, where trilinear is exact.
                        let core =
                            (0..3).all(|k| ci[k] > 1e-6 && ci[k] < dims[k] as f64 - 1.0 - 1e-6);
                        if core {
                            let want = a * q[0] + b * q[1] + c * q[2] + d0;
                            let got = f64::from(out[y * g.width + x]);
                            assert!((got - want).abs() < 1e-3, "({x}, {y}): {got} vs {want}");
                            checked += 1;
                        }
                    }
                }
                assert_matches_reference(&vol, &g, 1e-3);
            }
        }
        assert!(checked > 10_000, "only {checked} pixels checked");
    }

    #[test]
    fn fixture_mr_geometry_round_trips_and_reslice_matches_reference() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fixtures/tiny/imaging/mr.nii.gz");
        let vol = crate::ingest::nifti::read_nifti(&path, &Default::default()).unwrap();
        let m = *vol.lps_from_index();
        // The fixture must stay a hard case: off-diagonal (oblique/permuted) and non-unit.
        let off_diag: f64 = (0..3)
            .flat_map(|r| (0..3).map(move |c| (r, c)))
            .filter(|(r, c)| r != c)
            .map(|(r, c)| m[(r, c)].abs())
            .sum();
        assert!(off_diag > 0.1, "fixture MR affine is axis-aligned: {m}");
        let inv = m.try_inverse().unwrap();
        let d = vol.dims();
        let centre = vol
            .geometry
            .index_to_lps([
                (d[0] - 1) as f64 / 2.0,
                (d[1] - 1) as f64 / 2.0,
                (d[2] - 1) as f64 / 2.0,
            ])
            .coords;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (lo, hi) = vol.value_range().unwrap();
        let mut inside = 0;
        for trial in 0..8 {
            let p = random_plane(&mut rng, centre);
            let g = SliceGeometry::on_plane(&p, rng.random_range(-5.0..5.0), 48, 40, 1.1).unwrap();
            let u = Vector3::from(g.u_lps);
            let v = Vector3::from(g.v_lps);
            let n = Vector3::from(g.normal_lps);
            assert!((u.norm() - 1.0).abs() < 1e-12 && (v.norm() - 1.0).abs() < 1e-12);
            assert!(u.dot(&v).abs() < 1e-12 && (u.cross(&v) - n).norm() < 1e-12);
            assert!(u.dot(&Vector3::from(p.normal)).abs() < 1e-12);
            let lps_from_pixel = g.lps_from_pixel();
            let map = IndexMap::new(&vol.geometry, &g).unwrap();
            for _ in 0..200 {
                let (x, y) = (rng.random_range(-5.0..50.0), rng.random_range(-5.0..45.0));
                let q = lps_from_pixel * Vector4::new(x, y, 0.0, 1.0);
                let direct = g.pixel_to_lps(x, y);
                assert!((0..3).all(|k| (q[k] - direct[k]).abs() < 1e-9));
                let ijk = inv * q;
                let incremental: [f64; 3] =
                    std::array::from_fn(|k| map.base[k] + x * map.du[k] + y * map.dv[k]);
                assert!(
                    (0..3).all(|k| (ijk[k] - incremental[k]).abs() < 1e-9),
                    "trial {trial}"
                );
                let back = m * ijk;
                assert!(
                    (0..3).all(|k| (back[k] - q[k]).abs() < 1e-9),
                    "{back} vs {q}"
                );
                assert!((back[3] - 1.0).abs() < 1e-12);
            }
            inside += assert_matches_reference(&vol, &g, (hi - lo).abs() * 1e-5 + 1e-6);
        }
        assert!(inside > 1000, "only {inside} pixels inside the MR");
    }

    #[test]
    fn outside_pixels_get_the_outside_value_and_the_border_half_voxel_is_clamped() {
        let geo = VolumeGeometry::axis_aligned([7, 6, 5], [0.8, 0.8, 1.5], [0.0, 0.0, 0.0]);
        let vol = integer_volume(geo.clone());
        let axial = |k: f64, w: usize, h: usize, s: f64| {
            let through = geo.index_to_lps([(w - 1) as f64 * s / 1.6, (h - 1) as f64 * s / 1.6, k]);
            let p = plane([0.0, 0.0, 1.0], through.coords.into(), [1.0, 0.0, 0.0]);
            SliceGeometry::on_plane(&p, 0.0, w, h, s).unwrap()
        };
        // Within the half-voxel below k = 0 and above k = 4: edge slices replicated.
        for (k, edge) in [(-0.4, 0), (-0.499, 0), (4.3, 4), (4.499, 4)] {
            let out = reslice(&vol, &axial(k, 7, 6, 0.8), -1024.0);
            for y in 0..6 {
                for x in 0..7 {
                    assert_eq!(out[y * 7 + x], vol.at(x, y, edge), "k {k} ({x}, {y})");
                }
            }
        }
        // Beyond it: everything outside.
        for k in [-0.51, 4.51, -30.0, 1e9] {
            let out = reslice(&vol, &axial(k, 7, 6, 0.8), -1024.0);
            assert!(out.iter().all(|&v| v == -1024.0), "k {k}");
        }
        // In-plane: a 0.6 mm grid (0.75 voxel) from voxel (0, 0, 2) runs past i = 6.5, j = 5.5.
        let g = SliceGeometry {
            width: 12,
            height: 10,
            spacing_mm: 0.6,
            origin_lps_mm: geo.index_to_lps([0.0, 0.0, 2.0]).coords.into(),
            u_lps: [1.0, 0.0, 0.0],
            v_lps: [0.0, 1.0, 0.0],
            normal_lps: [0.0, 0.0, 1.0],
        };
        let out = reslice(&vol, &g, -1024.0);
        let mut seen = [0; 3];
        for y in 0..10 {
            for x in 0..12 {
                let (ci, cj) = (x as f64 * 0.75, y as f64 * 0.75);
                let v = out[y * 12 + x];
                if ci > 6.5 || cj > 5.5 {
                    assert_eq!(v, -1024.0, "({x}, {y})");
                    seen[0] += 1;
                } else {
                    assert_ne!(v, -1024.0, "({x}, {y})");
                    if ci >= 6.0 && cj >= 5.0 {
                        seen[2] += 1;
                        assert_eq!(v, vol.at(6, 5, 2), "corner border ({x}, {y})");
                    }
                    seen[1] += 1;
                }
            }
        }
        assert!(seen[0] > 20 && seen[1] > 20 && seen[2] == 1, "{seen:?}");
        assert_matches_reference(&vol, &g, 1e-4);
        // A singular affine: nothing can be sampled.
        let mut flat = vol.clone();
        flat.geometry.lps_from_index[(2, 2)] = 0.0;
        assert!(reslice(&flat, &g, 7.0).iter().all(|&v| v == 7.0));
        // One-voxel-thick volume: sampled within ±0.5 voxel of its only slice.
        let thin = integer_volume(VolumeGeometry::axis_aligned(
            [7, 6, 1],
            [0.8, 0.8, 1.5],
            [0.0; 3],
        ));
        let g0 = SliceGeometry {
            origin_lps_mm: [0.0, 0.0, 0.6],
            ..SliceGeometry::on_plane(
                &plane([0.0, 0.0, 1.0], [2.4, 2.0, 0.0], [1.0, 0.0, 0.0]),
                0.0,
                7,
                6,
                0.8,
            )
            .unwrap()
        };
        let out = reslice(&thin, &g0, -1.0);
        for y in 0..6 {
            for x in 0..7 {
                assert_eq!(out[y * 7 + x], thin.at(x, y, 0));
            }
        }
    }

    #[test]
    fn on_plane_refuses_unusable_planes_and_centres_on_the_entry() {
        let p = plane([0.0, 0.0, 2.0], [1.0, 2.0, 3.0], [1.0, 0.0, 0.5]);
        // Normal normalised, cut direction made perpendicular, entry projected, offset applied.
        let g = SliceGeometry::on_plane(&p, 4.0, 3, 5, 2.0).unwrap();
        assert_eq!(g.normal_lps, [0.0, 0.0, 1.0]);
        assert_eq!(g.u_lps, [1.0, 0.0, 0.0]);
        assert_eq!(g.v_lps, [0.0, 1.0, 0.0]);
        let centre = g.pixel_to_lps(1.0, 2.0);
        let want = [1.0, 2.0, 3.0 + 4.0];
        assert!(
            (0..3).all(|k| (centre[k] - want[k]).abs() < 1e-12),
            "{centre:?}"
        );
        let bad = [
            plane([0.0, 0.0, 1.0], [0.0; 3], [0.0, 0.0, 3.0]),
            plane([0.0, 0.0, 0.0], [0.0; 3], [1.0, 0.0, 0.0]),
            plane([0.0, 0.0, 1.0], [f64::NAN, 0.0, 0.0], [1.0, 0.0, 0.0]),
        ];
        for b in &bad {
            assert!(SliceGeometry::on_plane(b, 0.0, 4, 4, 1.0).is_err(), "{b:?}");
        }
        assert!(SliceGeometry::on_plane(&p, 0.0, 0, 4, 1.0).is_err());
        assert!(SliceGeometry::on_plane(&p, 0.0, 4, 4, 0.0).is_err());
        assert!(SliceGeometry::on_plane(&p, f64::INFINITY, 4, 4, 1.0).is_err());
    }

    #[test]
    fn window_to_u8_follows_the_dicom_linear_function() {
        // Soft-tissue window c 40, w 400: 0 for x ≤ 39.5 − 199.5 = −160, 255 for x > 239.
        let v = [-1024.0, -160.0, -159.9, 39.5, 239.0, 239.1, 3000.0];
        let out = window_to_u8(&v, 40.0, 400.0);
        assert_eq!(out[0], 0);
        assert_eq!(out[1], 0);
        assert_eq!(out[2], 0); // (0.1/399)·255 ≈ 0.06 rounds to 0
        assert_eq!(out[3], 128); // exactly half way: 127.5 rounds up
        assert_eq!(out[4], 255); // x = c − ½ + (w − 1)/2 is the top of the ramp
        assert_eq!(out[5], 255);
        assert_eq!(out[6], 255);
        // Monotone over a ramp, reaching both ends.
        let ramp: Vec<f32> = (-300..=300).map(|x| x as f32).collect();
        let w = window_to_u8(&ramp, 40.0, 400.0);
        assert!(w.windows(2).all(|p| p[0] <= p[1]));
        assert_eq!((w[0], w[600]), (0, 255));
        // Width 1 (and invalid smaller widths): a threshold at c − ½.
        for width in [1.0, 0.5, 0.0, -3.0] {
            assert_eq!(
                window_to_u8(&[-0.5, -0.49, 10.0], 0.0, width),
                [0, 255, 255]
            );
        }
        // Non-finite values.
        assert_eq!(
            window_to_u8(&[f32::NAN, f32::INFINITY, f32::NEG_INFINITY], 40.0, 400.0),
            [0, 255, 0]
        );
        assert!(window_to_u8(&[], 0.0, 1.0).is_empty());
    }

    #[test]
    fn bench_reslice_reports_throughput() {
        let report = bench_reslice();
        println!("{report}");
        assert!(report.contains("Mpx/s"), "{report}");
    }
}
