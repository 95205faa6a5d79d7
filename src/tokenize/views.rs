//! The imaging views of the PIT block: an isotropic CT (+ registered MR) region-of-interest
//! tensor centred on `knee_centre` for the trainer's 3D encoder, AP and lateral maximum
//! intensity projections of it, and plane-aware oblique key views of the CT around every
//! planned resection plane, all as deterministic 8-bit grayscale PNG bytes.
//!
//! Conventions: the ROI grid is axis-aligned with CT LPS (`i` → +x left, `j` → +y posterior,
//! `k` → +z superior), voxel `(i, j, k)` at `knee_centre + ((i, j, k) − (n − 1)/2)·spacing`.
//! Sampling is trilinear through [`mpr::reslice`] (one axial slice per `k`; in the MR's own
//! frame for the MR, the CT → MR map being rigid), so the ROI agrees with the key views.

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::mpr::{self, SliceGeometry};
use crate::error::{Error, Result};
use crate::geom::Pose;
use crate::ingest::case::Plan;
use crate::ingest::preop::{MrStatus, Preop};
use crate::ingest::volume::Volume;

/// Size and sampling of the ROI tensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoiOptions {
    /// Voxels along LPS x, y, z (default 96³).
    pub size: [usize; 3],
    /// Isotropic voxel pitch, mm (default 1.5).
    pub spacing_mm: f64,
    /// CT value outside the CT, HU (default −1024).
    pub ct_outside: f32,
    /// MR value outside the MR (default 0).
    pub mr_outside: f32,
    /// Largest ROI accepted, voxels (default 2²⁶), bounding memory.
    pub max_voxels: usize,
    /// Tolerance of the rigid check of `ct_from_mr` (default 1e-6).
    pub rigid_tolerance: f64,
}

impl Default for RoiOptions {
    fn default() -> Self {
        RoiOptions {
            size: [96; 3],
            spacing_mm: 1.5,
            ct_outside: -1024.0,
            mr_outside: 0.0,
            max_voxels: 1 << 26,
            rigid_tolerance: 1e-6,
        }
    }
}

/// CT (and registered MR) on one isotropic grid around the knee, for the 3D encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoiTensor {
    /// Voxels along LPS x, y, z.
    pub dims: [usize; 3],
    /// Isotropic voxel pitch, mm.
    pub spacing_mm: f64,
    /// Row-major ROI index → CT LPS (mm) affine.
    pub lps_from_index: [[f64; 4]; 4],
    /// CT, HU, `i` fastest.
    pub ct: Vec<f32>,
    /// Registered MR on the same grid (`None` without a registered MR).
    pub mr: Option<Vec<f32>>,
}

impl RoiTensor {
    /// CT LPS point (mm) of ROI voxel `(i, j, k)` (fractional allowed).
    pub fn index_to_lps(&self, ijk: [f64; 3]) -> [f64; 3] {
        let m = &self.lps_from_index;
        std::array::from_fn(|r| m[r][0] * ijk[0] + m[r][1] * ijk[1] + m[r][2] * ijk[2] + m[r][3])
    }
}

/// Window of the projection views.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MipOptions {
    /// Window centre, HU (default 400: bone).
    pub window_center: f32,
    /// Window width, HU (default 1800).
    pub window_width: f32,
}

impl Default for MipOptions {
    fn default() -> Self {
        MipOptions {
            window_center: 400.0,
            window_width: 1800.0,
        }
    }
}

/// A maximum-intensity projection of the ROI CT, with its orientation on screen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mip {
    /// `"ap"` (projected along LPS y) or `"lateral"` (along LPS x).
    pub view: String,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Pixel pitch, mm (the ROI spacing).
    pub spacing_mm: f64,
    /// LPS axis the maximum is taken along (viewing direction).
    pub projection_lps: [f64; 3],
    /// LPS direction of increasing column (image right).
    pub right_lps: [f64; 3],
    /// LPS direction toward row 0 (image up).
    pub up_lps: [f64; 3],
    /// Window centre applied, HU.
    pub window_center: f32,
    /// Window width applied, HU.
    pub window_width: f32,
    /// Grayscale 8-bit PNG.
    pub png: Vec<u8>,
}

/// Which oblique slices are taken around each planned plane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyViewOptions {
    /// Offsets along the plane normal (toward the resected side), mm (default −6, −3, 0, 3, 6).
    pub offsets_mm: Vec<f64>,
    /// Columns (default 128).
    pub width: usize,
    /// Rows (default 128).
    pub height: usize,
    /// Pixel pitch, mm (default 0.75).
    pub spacing_mm: f64,
    /// Window centre, HU (default 400).
    pub window_center: f32,
    /// Window width, HU (default 1800).
    pub window_width: f32,
    /// CT value outside the CT, HU (default −1024).
    pub outside_hu: f32,
}

impl Default for KeyViewOptions {
    fn default() -> Self {
        KeyViewOptions {
            offsets_mm: vec![-6.0, -3.0, 0.0, 3.0, 6.0],
            width: 128,
            height: 128,
            spacing_mm: 0.75,
            window_center: 400.0,
            window_width: 1800.0,
            outside_hu: -1024.0,
        }
    }
}

/// One oblique CT view at `offset_mm` from a planned plane, with where it lies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyView {
    /// Plane id.
    pub plane: String,
    /// Offset along the plane normal, mm.
    pub offset_mm: f64,
    /// Pixel grid in CT LPS.
    pub geometry: SliceGeometry,
    /// Grayscale 8-bit PNG.
    pub png: Vec<u8>,
}

/// All PIT imaging options.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PitOptions {
    /// ROI tensor.
    pub roi: RoiOptions,
    /// Projection views.
    pub mip: MipOptions,
    /// Plane key views.
    pub key_views: KeyViewOptions,
}

/// The imaging half of the PIT block of one case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PitImages {
    /// CT/MR ROI tensor.
    pub roi: RoiTensor,
    /// AP then lateral MIP.
    pub mips: Vec<Mip>,
    /// Key views, plane by plane in plan order, offsets in option order.
    pub key_views: Vec<KeyView>,
}

/// Refuses a volume whose voxel count does not match its grid (reslice would panic).
fn check_volume(v: &Volume, what: &str) -> Result<()> {
    let d = v.geometry.dims;
    if v.voxels.len() == d[0] * d[1] * d[2] {
        return Ok(());
    }
    let msg = format!(
        "{what} holds {} voxels for dimensions {d:?}",
        v.voxels.len()
    );
    Err(match v.provenance.sources.first() {
        Some(p) => Error::invalid(p, msg),
        None => Error::Config(msg),
    })
}

/// Samples `volume` on the ROI grid; `vol_from_ct` maps CT LPS to the volume's LPS.
fn resample(
    volume: &Volume,
    vol_from_ct: &Pose,
    origin_ct: Vector3<f64>,
    dims: [usize; 3],
    spacing: f64,
    outside: f32,
) -> Vec<f32> {
    let r = vol_from_ct.rotation;
    let u = r * Vector3::x();
    let v = r * Vector3::y();
    let n = r * Vector3::z();
    let slices: Vec<Vec<f32>> = (0..dims[2])
        .into_par_iter()
        .map(|k| {
            let o = origin_ct + Vector3::z() * (k as f64 * spacing);
            let g = SliceGeometry {
                width: dims[0],
                height: dims[1],
                spacing_mm: spacing,
                origin_lps_mm: (vol_from_ct * Point3::from(o)).coords.into(),
                u_lps: u.into(),
                v_lps: v.into(),
                normal_lps: n.into(),
            };
            mpr::reslice(volume, &g, outside)
        })
        .collect();
    slices.concat()
}

/// Resamples the CT and, when registered, the MR onto the ROI grid around `knee_centre`.
/// Refuses an empty or oversized grid and a non-positive spacing (config errors), a plan
/// without `knee_centre`, and a `ct_from_mr` that is not rigid.
pub fn roi_tensor(preop: &Preop, opts: &RoiOptions) -> Result<RoiTensor> {
    let dims = opts.size;
    let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    match n {
        Some(0) => {
            return Err(Error::Config(format!("ROI size {dims:?} is empty")));
        }
        Some(n) if n <= opts.max_voxels => {}
        _ => {
            return Err(Error::Config(format!(
                "ROI size {dims:?} exceeds the limit of {} voxels",
                opts.max_voxels
            )));
        }
    }
    let s = opts.spacing_mm;
    if !(s.is_finite() && s > 0.0) {
        return Err(Error::Config(format!("ROI spacing {s} mm is not positive")));
    }
    check_volume(&preop.ct, "CT")?;
    let centre = super::segment::knee_centre(&preop.plan)?;
    let origin = centre - Vector3::from(dims.map(|d| (d as f64 - 1.0) / 2.0 * s));
    let mut lps_from_index = [[0.0; 4]; 4];
    for a in 0..3 {
        lps_from_index[a][a] = s;
        lps_from_index[a][3] = origin[a];
    }
    lps_from_index[3][3] = 1.0;
    let mr_input = match (&preop.mr, &preop.registration.ct_from_mr, preop.mr_status) {
        (Some(mr), Some(t), MrStatus::Registered) => {
            check_volume(mr, "MR")?;
            let ct_from_mr = t
                .matrix
                .to_pose(opts.rigid_tolerance)
                .map_err(|e| Error::Config(format!("registration ct_from_mr is not rigid: {e}")))?;
            Some((mr, ct_from_mr.inverse()))
        }
        _ => None,
    };
    let (ct, mr) = rayon::join(
        || {
            resample(
                &preop.ct,
                &Pose::identity(),
                origin,
                dims,
                s,
                opts.ct_outside,
            )
        },
        || {
            mr_input
                .as_ref()
                .map(|(mr, mr_from_ct)| resample(mr, mr_from_ct, origin, dims, s, opts.mr_outside))
        },
    );
    Ok(RoiTensor {
        dims,
        spacing_mm: s,
        lps_from_index,
        ct,
        mr,
    })
}

/// Encodes `pixels` (`height` rows of `width`) as an 8-bit grayscale PNG (deterministic:
/// no timestamps or text chunks).
pub fn encode_gray_png(width: usize, height: usize, pixels: &[u8]) -> Result<Vec<u8>> {
    let bad = |e: String| Error::Config(format!("PNG {width}×{height}: {e}"));
    if pixels.len() != width * height {
        return Err(bad(format!("{} pixels given", pixels.len())));
    }
    let w = u32::try_from(width).map_err(|e| bad(e.to_string()))?;
    let h = u32::try_from(height).map_err(|e| bad(e.to_string()))?;
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(|e| bad(e.to_string()))?;
        writer
            .write_image_data(pixels)
            .map_err(|e| bad(e.to_string()))?;
        writer.finish().map_err(|e| bad(e.to_string()))?;
    }
    Ok(out)
}

/// AP (along LPS y: right = +x, the patient's left; up = +z) and lateral (along LPS x:
/// right = −y, anterior; up = +z) maximum-intensity projections of the ROI CT, windowed.
pub fn mips(roi: &RoiTensor, opts: &MipOptions) -> Result<Vec<Mip>> {
    let [nx, ny, nz] = roi.dims;
    if roi.ct.len() != nx * ny * nz || roi.ct.is_empty() {
        return Err(Error::Config(format!(
            "ROI CT holds {} values for dimensions {:?}",
            roi.ct.len(),
            roi.dims
        )));
    }
    let at = |i: usize, j: usize, k: usize| roi.ct[i + nx * (j + ny * k)];
    let max = |it: &mut dyn Iterator<Item = f32>| it.fold(f32::NEG_INFINITY, f32::max);
    // Row r is z index nz − 1 − r (superior up).
    let ap: Vec<f32> = (0..nz * nx)
        .map(|p| {
            let (r, c) = (p / nx, p % nx);
            max(&mut (0..ny).map(|j| at(c, j, nz - 1 - r)))
        })
        .collect();
    let lateral: Vec<f32> = (0..nz * ny)
        .map(|p| {
            let (r, c) = (p / ny, p % ny);
            max(&mut (0..nx).map(|i| at(i, ny - 1 - c, nz - 1 - r)))
        })
        .collect();
    let make = |view: &str, width, values: &[f32], proj, right| -> Result<Mip> {
        let gray = mpr::window_to_u8(values, opts.window_center, opts.window_width);
        Ok(Mip {
            view: view.into(),
            width,
            height: nz,
            spacing_mm: roi.spacing_mm,
            projection_lps: proj,
            right_lps: right,
            up_lps: [0.0, 0.0, 1.0],
            window_center: opts.window_center,
            window_width: opts.window_width,
            png: encode_gray_png(width, nz, &gray)?,
        })
    };
    Ok(vec![
        make("ap", nx, &ap, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])?,
        make("lateral", ny, &lateral, [1.0, 0.0, 0.0], [0.0, -1.0, 0.0])?,
    ])
}

/// The key-view grids: for each planned plane (plan order), one [`SliceGeometry::on_plane`]
/// per offset (option order), as `(plane id, offset, geometry)`.
pub fn key_view_geometries(
    plan: &Plan,
    opts: &KeyViewOptions,
) -> Result<Vec<(String, f64, SliceGeometry)>> {
    let mut out = Vec::with_capacity(plan.planes.len() * opts.offsets_mm.len());
    for plane in &plan.planes {
        for &off in &opts.offsets_mm {
            let g = SliceGeometry::on_plane(plane, off, opts.width, opts.height, opts.spacing_mm)?;
            out.push((plane.id.clone(), off, g));
        }
    }
    Ok(out)
}

/// Oblique CT key views around every planned plane, windowed and PNG-encoded.
pub fn key_views(ct: &Volume, plan: &Plan, opts: &KeyViewOptions) -> Result<Vec<KeyView>> {
    check_volume(ct, "CT")?;
    key_view_geometries(plan, opts)?
        .into_par_iter()
        .map(|(plane, offset_mm, geometry)| {
            let values = mpr::reslice(ct, &geometry, opts.outside_hu);
            let gray = mpr::window_to_u8(&values, opts.window_center, opts.window_width);
            Ok(KeyView {
                plane,
                offset_mm,
                geometry,
                png: encode_gray_png(geometry.width, geometry.height, &gray)?,
            })
        })
        .collect()
}

/// The PIT images of a case: ROI tensor, its AP/lateral MIPs and the plane key views.
pub fn pit_images(preop: &Preop, opts: &PitOptions) -> Result<PitImages> {
    let roi = roi_tensor(preop, &opts.roi)?;
    let mips = mips(&roi, &opts.mip)?;
    let key_views = key_views(&preop.ct, &preop.plan, &opts.key_views)?;
    Ok(PitImages {
        roi,
        mips,
        key_views,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::case::Bone;
    use crate::ingest::case_streams::Case;
    use crate::ingest::preop::{PreopOptions, read_preop};
    use crate::synth::anatomy::Structure;
    use crate::tokenize::segment::{SegmentOptions, segment_bones, testkit};

    fn fixture() -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny")
    }

    fn decode(png_bytes: &[u8]) -> (u32, u32, Vec<u8>) {
        let dec = png::Decoder::new(std::io::Cursor::new(png_bytes));
        let mut reader = dec.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Grayscale);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    /// Reference trilinear value of `v` at LPS `p` (interior points only).
    fn trilinear(v: &Volume, p: [f64; 3]) -> f32 {
        let inv = v.geometry.lps_from_index.try_inverse().unwrap();
        let c = inv.transform_point(&Point3::from(p));
        let d = v.geometry.dims;
        for a in 0..3 {
            assert!(c[a] >= 0.0 && c[a] <= d[a] as f64 - 1.0, "{c:?} outside");
        }
        let i0 = c.map(|x| x.floor().max(0.0));
        let mut acc = 0.0f64;
        for corner in 0..8 {
            let mut w = 1.0;
            let mut idx = [0usize; 3];
            for a in 0..3 {
                let up = (corner >> a) & 1 == 1;
                let f = c[a] - i0[a];
                let ia = (i0[a] as usize + usize::from(up)).min(d[a] - 1);
                idx[a] = ia;
                w *= if up { f } else { 1.0 - f };
            }
            acc += w * f64::from(v.at(idx[0], idx[1], idx[2]));
        }
        acc as f32
    }

    /// Key views of the synthetic CT show the bone cut by the planned plane where ground truth
    /// says: per plane, the segmentation and the windowed PNG vs the analytic bone section.
    #[test]
    fn key_views_show_the_bone_cut_where_ground_truth_says() {
        // 1 mm voxels: nearest-neighbour labels are within half a voxel of the surface, and the
        // 200 HU threshold sits ~0.4 mm outside it, so a section's edge band is ~1 mm wide.
        const LABEL_IOU: f64 = 0.88;
        const LABEL_CENTROID_MM: f64 = 1.0;
        let (anatomy, plan, ct) = testkit::knee_ct(1.0, true);
        let seg = segment_bones(&ct, &plan, &SegmentOptions::default()).unwrap();
        let labels = seg.labels();
        let opts = KeyViewOptions::default();
        let views = key_views(&ct, &plan, &opts).unwrap();
        assert_eq!(views.len(), 6 * 5);
        let inv = ct.geometry.lps_from_index.try_inverse().unwrap();
        let anat_from_ct = anatomy.ct_from_anat.inverse();
        let d = ct.geometry.dims;
        // Gray level of the threshold: a pixel above it is at or above 200 HU.
        let gray_threshold = mpr::window_to_u8(&[200.0], opts.window_center, opts.window_width)[0];
        let label_at = |p: [f64; 3]| {
            let c = inv.transform_point(&Point3::from(p));
            let r = c.map(|x| x.round());
            if (0..3).any(|a| r[a] < 0.0 || r[a] > d[a] as f64 - 1.0) {
                return 0;
            }
            labels[ct
                .geometry
                .linear(r[0] as usize, r[1] as usize, r[2] as usize)]
        };
        for view in views.iter().filter(|v| v.offset_mm == 0.0) {
            let plane = plan.planes.iter().find(|p| p.id == view.plane).unwrap();
            let (structure, label) = match plane.bone {
                Bone::Femur => (Structure::Femur, 1),
                Bone::Tibia => (Structure::Tibia, 2),
            };
            let (w, h, gray) = decode(&view.png);
            let g = &view.geometry;
            assert_eq!((w as usize, h as usize), (g.width, g.height));
            // [truth ∧ seg, truth ∨ seg] and centroid sums, for labels and for the PNG.
            let mut lab = Overlap::default();
            let mut img = Overlap::default();
            let mut off = Overlap::default();
            for y in 0..g.height {
                for x in 0..g.width {
                    let p = g.pixel_to_lps(x as f64, y as f64);
                    let q = (anat_from_ct * Point3::from(p)).coords;
                    let truth = anatomy.structure_sdf(structure, &q) < 0.0;
                    let any_bone = Structure::ALL
                        .iter()
                        .any(|&s| anatomy.structure_sdf(s, &q) < 0.0);
                    let xy = [x as f64, y as f64];
                    lab.add(truth, label_at(p) == label, xy);
                    // The same truth 3 mm off along the view's columns: a misplaced view.
                    let q3 = (anat_from_ct
                        * Point3::from(g.pixel_to_lps(x as f64 + 3.0 / g.spacing_mm, y as f64)))
                    .coords;
                    off.add(
                        anatomy.structure_sdf(structure, &q3) < 0.0,
                        label_at(p) == label,
                        xy,
                    );
                    img.add(any_bone, gray[y * g.width + x] > gray_threshold, xy);
                }
            }
            let (iou, dc) = lab.result(g.spacing_mm);
            let (iou_png, dc_png) = img.result(g.spacing_mm);
            let (iou_off, dc_off) = off.result(g.spacing_mm);
            println!(
                "{}: section {:.0} mm², labels IoU {iou:.3} centroid {dc:.2} mm; \
                 PNG IoU {iou_png:.3} centroid {dc_png:.2} mm; \
                 3 mm misplaced: IoU {iou_off:.3} centroid {dc_off:.2} mm",
                view.plane,
                lab.truth as f64 * g.spacing_mm * g.spacing_mm
            );
            assert!(lab.truth > 300, "{}: plane misses its bone", view.plane);
            // The tolerance tells a 3 mm misplacement apart.
            assert!(
                iou_off < LABEL_IOU || dc_off > LABEL_CENTROID_MM,
                "{}: misplaced by 3 mm yet IoU {iou_off}, centroid {dc_off}",
                view.plane
            );
            assert!(
                iou >= LABEL_IOU && dc <= LABEL_CENTROID_MM,
                "{}: {iou} {dc}",
                view.plane
            );
            assert!(
                iou_png >= 0.85 && dc_png <= 1.5,
                "{}: {iou_png} {dc_png}",
                view.plane
            );
        }
        // The section shrinks toward the resected side's free end or changes: views differ.
        let a = &views[0].png;
        assert!(views[1..5].iter().all(|v| &v.png != a));
    }

    #[derive(Default)]
    struct Overlap {
        truth: usize,
        both: usize,
        either: usize,
        sum_truth: [f64; 2],
        sum_seg: [f64; 2],
        seg: usize,
    }

    impl Overlap {
        fn add(&mut self, truth: bool, seg: bool, xy: [f64; 2]) {
            self.both += usize::from(truth && seg);
            self.either += usize::from(truth || seg);
            if truth {
                self.truth += 1;
                self.sum_truth[0] += xy[0];
                self.sum_truth[1] += xy[1];
            }
            if seg {
                self.seg += 1;
                self.sum_seg[0] += xy[0];
                self.sum_seg[1] += xy[1];
            }
        }

        /// IoU and centroid distance (mm).
        fn result(&self, spacing: f64) -> (f64, f64) {
            let iou = self.both as f64 / self.either.max(1) as f64;
            let c = |s: [f64; 2], n: usize| [s[0] / n.max(1) as f64, s[1] / n.max(1) as f64];
            let (a, b) = (c(self.sum_truth, self.truth), c(self.sum_seg, self.seg));
            (iou, (a[0] - b[0]).hypot(a[1] - b[1]) * spacing)
        }
    }

    #[test]
    fn roi_samples_the_ct_and_the_registered_mr_where_they_are() {
        let preop = read_preop(&Case::open(&fixture()).unwrap(), &PreopOptions::default()).unwrap();
        let truth = crate::synth::read_truth(&fixture()).unwrap();
        let opts = RoiOptions {
            size: [40, 36, 44],
            spacing_mm: 2.0,
            ..Default::default()
        };
        let roi = roi_tensor(&preop, &opts).unwrap();
        assert_eq!(roi.ct.len(), 40 * 36 * 44);
        let mr_roi = roi.mr.as_ref().expect("fixture MR is registered");
        // The ROI centre is the knee centre.
        let kc = preop.plan.landmarks["knee_centre"].position_mm;
        let c = roi.index_to_lps([19.5, 17.5, 21.5]);
        assert!((0..3).all(|a| (c[a] - kc[a]).abs() < 1e-9), "{c:?}");
        let mr = preop.mr.as_ref().unwrap();
        let mr_from_ct = preop
            .registration
            .ct_from_mr
            .as_ref()
            .unwrap()
            .matrix
            .to_pose(1e-6)
            .unwrap()
            .inverse();
        let mut worst = [0.0f32; 2];
        for (n, ijk) in [
            [3, 5, 7],
            [20, 18, 22],
            [39, 0, 43],
            [11, 30, 2],
            [27, 9, 35],
        ]
        .iter()
        .enumerate()
        {
            let l = ijk[0] + 40 * (ijk[1] + 36 * ijk[2]);
            let p = roi.index_to_lps(ijk.map(|v| v as f64));
            let want = trilinear(&preop.ct, p);
            worst[0] = worst[0].max((roi.ct[l] - want).abs());
            let pm = (mr_from_ct * Point3::from(p)).coords.into();
            let want_mr = trilinear(mr, pm);
            worst[1] = worst[1].max((mr_roi[l] - want_mr).abs());
            println!(
                "ROI voxel {n} {ijk:?}: CT {} vs {want}, MR {} vs {want_mr}",
                roi.ct[l], mr_roi[l]
            );
        }
        assert!(worst[0] < 0.05 && worst[1] < 0.05, "{worst:?}");
        // Anatomically: deep muscle and deep cancellous bone carry their T1 values in the MR
        // ROI (a misplaced MR would mix them), and the CT says the same.
        let anat_from_ct = truth.anatomy.ct_from_anat.inverse();
        let mut sums = [[0.0f64; 3]; 2];
        for k in 0..44 {
            for j in 0..36 {
                for i in 0..40 {
                    let p = roi.index_to_lps([i as f64, j as f64, k as f64]);
                    let q = (anat_from_ct * Point3::from(p)).coords;
                    let bone = Structure::ALL
                        .iter()
                        .map(|&s| truth.anatomy.structure_sdf(s, &q))
                        .fold(f64::INFINITY, f64::min);
                    let leg = truth.anatomy.leg_sdf(&q);
                    let class = if bone < -7.0 && q.z.abs() < 60.0 {
                        0
                    } else if bone > 8.0 && leg < -16.0 {
                        1
                    } else {
                        continue;
                    };
                    let l = i + 40 * (j + 36 * k);
                    sums[class][0] += f64::from(mr_roi[l]);
                    sums[class][1] += f64::from(roi.ct[l]);
                    sums[class][2] += 1.0;
                }
            }
        }
        let mean = |s: [f64; 3]| (s[0] / s[2], s[1] / s[2], s[2]);
        let (mr_bone, ct_bone, nb) = mean(sums[0]);
        let (mr_muscle, ct_muscle, nm) = mean(sums[1]);
        println!(
            "ROI deep cancellous ({nb}): MR {mr_bone:.0} CT {ct_bone:.0}; \
             deep muscle ({nm}): MR {mr_muscle:.0} CT {ct_muscle:.0}"
        );
        assert!(nb > 50.0 && nm > 50.0);
        assert!((mr_bone - 640.0).abs() < 60.0 && (mr_muscle - 340.0).abs() < 50.0);
        assert!((ct_bone - 320.0).abs() < 40.0 && (ct_muscle - 45.0).abs() < 30.0);
    }

    #[test]
    fn pit_images_are_deterministic_pngs_of_the_expected_size() {
        let preop = read_preop(&Case::open(&fixture()).unwrap(), &PreopOptions::default()).unwrap();
        let opts = PitOptions {
            roi: RoiOptions {
                size: [64, 48, 80],
                ..Default::default()
            },
            ..Default::default()
        };
        let a = pit_images(&preop, &opts).unwrap();
        let b = pit_images(&preop, &opts).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.key_views.len(), 30);
        assert_eq!(a.mips.len(), 2);
        let (w, h, ap) = decode(&a.mips[0].png);
        assert_eq!((a.mips[0].view.as_str(), w, h), ("ap", 64, 80));
        let (w, h, lat) = decode(&a.mips[1].png);
        assert_eq!((a.mips[1].view.as_str(), w, h), ("lateral", 48, 80));
        // Pixels are the windowed maximum along the projection axis.
        let roi = &a.roi;
        let at = |i: usize, j: usize, k: usize| roi.ct[i + 64 * (j + 48 * k)];
        for (r, c) in [(0, 0), (40, 32), (79, 63), (25, 10)] {
            let m = (0..48).map(|j| at(c, j, 79 - r)).fold(f32::MIN, f32::max);
            assert_eq!(ap[r * 64 + c], mpr::window_to_u8(&[m], 400.0, 1800.0)[0]);
        }
        for (r, c) in [(0, 0), (40, 24), (79, 47), (60, 5)] {
            let m = (0..64)
                .map(|i| at(i, 47 - c, 79 - r))
                .fold(f32::MIN, f32::max);
            assert_eq!(lat[r * 48 + c], mpr::window_to_u8(&[m], 400.0, 1800.0)[0]);
        }
        assert!(ap.iter().any(|&g| g > 200) && lat.iter().any(|&g| g > 200));
        for v in &a.key_views {
            let (w, h, _) = decode(&v.png);
            assert_eq!((w, h), (128, 128), "{}", v.plane);
        }
        let kv = key_view_geometries(&preop.plan, &opts.key_views).unwrap();
        assert_eq!(kv[2].0, a.key_views[2].plane);
        assert_eq!(kv[2].2, a.key_views[2].geometry);
    }

    #[test]
    fn refusals_are_config_errors() {
        let preop = read_preop(&Case::open(&fixture()).unwrap(), &PreopOptions::default()).unwrap();
        for roi in [
            RoiOptions {
                size: [0, 96, 96],
                ..Default::default()
            },
            RoiOptions {
                spacing_mm: 0.0,
                ..Default::default()
            },
            RoiOptions {
                size: [usize::MAX, 2, 2],
                ..Default::default()
            },
        ] {
            let e = roi_tensor(&preop, &roi).unwrap_err();
            assert!(matches!(e, Error::Config(_)), "{e}");
            println!("{e}");
        }
        let kv = KeyViewOptions {
            width: 0,
            ..Default::default()
        };
        assert!(matches!(
            key_views(&preop.ct, &preop.plan, &kv),
            Err(Error::Config(_))
        ));
        let mut broken = preop.ct.clone();
        broken.voxels.truncate(10);
        assert!(key_views(&broken, &preop.plan, &KeyViewOptions::default()).is_err());
        assert!(encode_gray_png(3, 3, &[0; 8]).is_err());
    }
}
