//! Bone segmentation of the preoperative CT for the PIT block: a HU threshold, per-slice
//! filling of enclosed cavities (the fatty marrow of the shafts), 6-connected components,
//! and femur/tibia identified by the plan's landmarks, with shape descriptors per bone.
//!
//! Rules, in order:
//! 1. Foreground is `HU ≥ threshold_hu` (NaN is background). With `fill_holes`, background
//!    pixels of a slice (third index axis) that are not 4-connected to that slice's border are
//!    foreground too, so a cortical ring with marrow inside segments as solid bone.
//! 2. Components are 6-connected, numbered in scan order (deterministic).
//! 3. Each landmark (except the reference point `knee_centre`, which lies in the joint space)
//!    votes for the component at its voxel, or the nearest foreground voxel within
//!    `landmark_search_mm`. A bone takes the component with most votes (ties: larger, then
//!    earlier). A bone with no vote is refused.
//! 4. When both bones take the same component (the threshold bridges the joint), it is split
//!    by the plane through the midpoint of `knee_centre` and `tibial_plateau_centre`,
//!    perpendicular to the axis from the mean tibia landmark to the mean femur landmark: the
//!    femur side is labelled femur, the other tibia; each side is re-labelled into components
//!    and the bone keeps the side component its landmarks vote for.
//! 5. Every other component of at least `min_component_voxels` counts in `other_components`.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geom::VolumeGeometry;
use crate::ingest::case::{Bone, Plan};
use crate::ingest::volume::Volume;

/// Label of background voxels.
pub const LABEL_BACKGROUND: u8 = 0;
/// Label of femur voxels.
pub const LABEL_FEMUR: u8 = 1;
/// Label of tibia voxels.
pub const LABEL_TIBIA: u8 = 2;

/// The reference landmark every position is given relative to.
pub const REFERENCE_LANDMARK: &str = "knee_centre";
/// The tibial landmark that, with the reference, places the split plane.
pub const PLATEAU_LANDMARK: &str = "tibial_plateau_centre";

/// How the CT is segmented; every limit is configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentOptions {
    /// Bone threshold, HU (default 200: above muscle and cartilage, below cancellous bone).
    pub threshold_hu: f32,
    /// Fill cavities enclosed within a slice (default true: shaft marrow is below threshold).
    pub fill_holes: bool,
    /// How far from a landmark the nearest bone voxel is looked for, mm (default 3).
    pub landmark_search_mm: f64,
    /// Smallest component counted in `other_components`, voxels (default 27).
    pub min_component_voxels: usize,
    /// Largest CT accepted, voxels (default 2²⁸), bounding the label memory.
    pub max_voxels: usize,
}

impl Default for SegmentOptions {
    fn default() -> Self {
        SegmentOptions {
            threshold_hu: 200.0,
            fill_holes: true,
            landmark_search_mm: 3.0,
            min_component_voxels: 27,
            max_voxels: 1 << 28,
        }
    }
}

/// Size, position and shape of one segmented bone, for the PIT descriptor tokens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoneDescriptor {
    /// Voxels labelled with this bone.
    pub voxels: usize,
    /// Volume, millilitres.
    pub volume_ml: f64,
    /// Centroid of the voxel centres relative to `knee_centre`, CT LPS mm.
    pub centroid_mm: [f64; 3],
    /// Unit eigenvectors of the voxel-position covariance, largest variance first; the
    /// largest-magnitude component of the first two is positive, the third is their cross
    /// product (right-handed).
    pub principal_axes: [[f64; 3]; 3],
    /// Standard deviation of the voxel positions along each principal axis, mm.
    pub axis_sd_mm: [f64; 3],
    /// `[min, max]` of the voxel centres' projections on each principal axis, relative to
    /// the centroid, mm.
    pub extents_mm: [[f64; 2]; 3],
}

/// The labelled CT: femur and tibia with their descriptors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoneSegmentation {
    /// CT grid size `[i, j, k]`.
    pub dims: [usize; 3],
    /// The labelled voxels as runs along the first index axis, in linear-index order
    /// (background is every voxel no run covers); [`BoneSegmentation::labels`] expands them.
    pub runs: Vec<LabelRun>,
    /// Threshold used, HU.
    pub threshold_hu: f32,
    /// True when one component held both bones and was split by the joint plane.
    pub split_at_joint: bool,
    /// The femur.
    pub femur: BoneDescriptor,
    /// The tibia.
    pub tibia: BoneDescriptor,
    /// Components (of at least `min_component_voxels`) that are neither bone, e.g. patella.
    pub other_components: usize,
}

/// Voxels `start..end` along `i` of grid row `row = j + dims[1]·k`, all with one label.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LabelRun {
    /// `j + dims[1]·k`.
    pub row: u32,
    /// First `i`.
    pub start: u32,
    /// One past the last `i`.
    pub end: u32,
    /// [`LABEL_FEMUR`] or [`LABEL_TIBIA`].
    pub label: u8,
}

impl BoneSegmentation {
    /// One label per CT voxel, i fastest: 0 background, 1 femur, 2 tibia.
    pub fn labels(&self) -> Vec<u8> {
        let [nx, ny, nz] = self.dims;
        let mut out = vec![LABEL_BACKGROUND; nx * ny * nz];
        for r in &self.runs {
            let at = r.row as usize * nx;
            out[at + r.start as usize..at + r.end as usize].fill(r.label);
        }
        out
    }
}

/// Foreground of a volume as runs along `i`: `(row, start, end)` with `row = j + ny·k`,
/// sorted by row then start (linear-index order). A knee CT is mostly background, so every
/// stage after thresholding works on runs, never on a voxel-sized array.
struct RunVolume {
    dims: [usize; 3],
    runs: Vec<(u32, u32, u32)>,
    /// First run of each row; one past the last at the end (`ny·nz + 1` entries).
    row_start: Vec<u32>,
}

impl RunVolume {
    /// From runs in linear-index order.
    fn new(dims: [usize; 3], runs: Vec<(u32, u32, u32)>) -> RunVolume {
        let rows = dims[1] * dims[2];
        let mut row_start = Vec::with_capacity(rows + 1);
        let mut r = 0usize;
        for row in 0..rows {
            while r < runs.len() && (runs[r].0 as usize) < row {
                r += 1;
            }
            row_start.push(r as u32);
        }
        row_start.push(runs.len() as u32);
        RunVolume {
            dims,
            runs,
            row_start,
        }
    }

    /// The runs of a voxel mask (tests and small grids).
    #[cfg(test)]
    fn from_mask(mask: &[bool], dims: [usize; 3]) -> RunVolume {
        let mut runs = Vec::new();
        for (row, line) in mask.chunks_exact(dims[0]).enumerate() {
            push_runs(&mut runs, row as u32, line);
        }
        RunVolume::new(dims, runs)
    }

    fn row(&self, row: usize) -> std::ops::Range<usize> {
        self.row_start[row] as usize..self.row_start[row + 1] as usize
    }

    /// Index of the run holding voxel `(i, j, k)`, if any.
    fn run_at(&self, i: usize, j: usize, k: usize) -> Option<usize> {
        let range = self.row(j + self.dims[1] * k);
        let runs = &self.runs[range.clone()];
        let p = runs.partition_point(|&(_, _, end)| end as usize <= i);
        (p < runs.len() && runs[p].1 as usize <= i).then_some(range.start + p)
    }
}

/// Appends the runs of `true` in `line` (row `row`).
fn push_runs(runs: &mut Vec<(u32, u32, u32)>, row: u32, line: &[bool]) {
    let mut i = 0;
    while i < line.len() {
        match line[i..].iter().position(|&m| m) {
            None => break,
            Some(d) => i += d,
        }
        let len = line[i..].iter().position(|&m| !m).unwrap_or(line.len() - i);
        runs.push((row, i as u32, (i + len) as u32));
        i += len;
    }
}

/// Connected components of a run volume: `1..=sizes.len()` component ids per run.
struct Components {
    volume: RunVolume,
    /// Component id of each run.
    run_ids: Vec<u32>,
    /// Voxels of component `id` at `sizes[id - 1]`.
    sizes: Vec<usize>,
}

impl Components {
    /// Component id at voxel `(i, j, k)`, 0 for background.
    fn id_at(&self, i: usize, j: usize, k: usize) -> u32 {
        self.volume.run_at(i, j, k).map_or(0, |r| self.run_ids[r])
    }
}

/// 6-connected components of `volume`, numbered in scan order: runs that share a column
/// with a run of the previous row (`j − 1`) or slice (`k − 1`) are joined (union-find).
fn components(volume: RunVolume) -> Components {
    let [_, ny, nz] = volume.dims;
    let n = volume.runs.len();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn root(parent: &mut [u32], mut r: u32) -> u32 {
        while parent[r as usize] != r {
            parent[r as usize] = parent[parent[r as usize] as usize];
            r = parent[r as usize];
        }
        r
    }
    let runs = &volume.runs;
    let join_rows =
        |parent: &mut Vec<u32>, above: std::ops::Range<usize>, here: std::ops::Range<usize>| {
            let (mut p, mut q) = (above.start, here.start);
            while p < above.end && q < here.end {
                let (_, pa, pb) = runs[p];
                let (_, qa, qb) = runs[q];
                if pa < qb && qa < pb {
                    let (rp, rq) = (root(parent, p as u32), root(parent, q as u32));
                    if rp != rq {
                        parent[rp.max(rq) as usize] = rp.min(rq);
                    }
                }
                if pb <= qb {
                    p += 1;
                } else {
                    q += 1;
                }
            }
        };
    for k in 0..nz {
        for j in 0..ny {
            let row = j + ny * k;
            let here = volume.row(row);
            if here.is_empty() {
                continue;
            }
            if j > 0 {
                join_rows(&mut parent, volume.row(row - 1), here.clone());
            }
            if k > 0 {
                join_rows(&mut parent, volume.row(row - ny), here);
            }
        }
    }
    // Ids in scan order: a component's first run in linear order is where it starts.
    let mut id_of_root = vec![0u32; n];
    let mut run_ids = Vec::with_capacity(n);
    let mut sizes = Vec::new();
    for (r, &(_, a, b)) in volume.runs.iter().enumerate() {
        let rt = root(&mut parent, r as u32) as usize;
        if id_of_root[rt] == 0 {
            sizes.push(0);
            id_of_root[rt] = sizes.len() as u32;
        }
        let id = id_of_root[rt];
        run_ids.push(id);
        sizes[id as usize - 1] += (b - a) as usize;
    }
    Components {
        volume,
        run_ids,
        sizes,
    }
}

/// The thresholded, hole-filled foreground of `ct` as runs, slice by slice in parallel (one
/// slice-sized mask per thread).
fn foreground_runs(ct: &Volume, threshold_hu: f32, fill_holes: bool) -> RunVolume {
    let [nx, ny, nz] = ct.geometry.dims;
    let per_slice: Vec<Vec<(u32, u32, u32)>> = ct
        .voxels
        .par_chunks(nx * ny)
        .enumerate()
        .map_init(
            || (vec![false; nx * ny], SliceRuns::default()),
            |(mask, holes), (k, slice)| {
                for (m, &v) in mask.iter_mut().zip(slice) {
                    *m = v >= threshold_hu;
                }
                if fill_holes {
                    holes.fill_holes(mask, nx, ny);
                }
                let mut runs = Vec::new();
                for (j, line) in mask.chunks_exact(nx).enumerate() {
                    push_runs(&mut runs, (j + ny * k) as u32, line);
                }
                runs
            },
        )
        .collect();
    RunVolume::new([nx, ny, nz], per_slice.concat())
}

/// Sets background pixels of each `k` slice that are not 4-connected to its border.
///
/// Works on runs of background along rows rather than pixels: runs of neighbouring rows
/// that overlap are joined (union-find), a run on the border marks its set as outside, and
/// the runs of the remaining sets are filled. A CT slice is mostly background, so this is
/// about ten times faster than a pixel flood fill.
#[cfg(test)]
fn fill_slice_holes(mask: &mut [bool], dims: [usize; 3]) {
    let [nx, ny, _] = dims;
    if nx == 0 || ny == 0 {
        return;
    }
    mask.par_chunks_mut(nx * ny)
        .for_each_init(SliceRuns::default, |runs, slice| {
            runs.fill_holes(slice, nx, ny)
        });
}

/// Background runs of one slice and their union-find forest (buffers reused per slice).
#[derive(Default)]
struct SliceRuns {
    /// `(row, first column, one past the last column)`.
    runs: Vec<(usize, usize, usize)>,
    /// First run of each row, and one past the last row's runs at the end.
    row_start: Vec<usize>,
    parent: Vec<usize>,
    outside: Vec<bool>,
}

impl SliceRuns {
    fn root(&mut self, mut r: usize) -> usize {
        while self.parent[r] != r {
            self.parent[r] = self.parent[self.parent[r]];
            r = self.parent[r];
        }
        r
    }

    fn join(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.root(a), self.root(b));
        if ra != rb {
            let (lo, hi) = (ra.min(rb), ra.max(rb));
            self.parent[hi] = lo;
            self.outside[lo] |= self.outside[hi];
        }
    }

    fn fill_holes(&mut self, slice: &mut [bool], nx: usize, ny: usize) {
        self.runs.clear();
        self.row_start.clear();
        for (j, row) in slice.chunks_exact(nx).enumerate() {
            self.row_start.push(self.runs.len());
            let mut i = 0;
            while i < nx {
                match row[i..].iter().position(|&m| !m) {
                    None => break,
                    Some(d) => i += d,
                }
                let len = row[i..].iter().position(|&m| m).unwrap_or(nx - i);
                self.runs.push((j, i, i + len));
                i += len;
            }
        }
        self.row_start.push(self.runs.len());
        let n = self.runs.len();
        self.parent.clear();
        self.parent.extend(0..n);
        self.outside.clear();
        self.outside.extend(
            self.runs
                .iter()
                .map(|&(j, a, b)| j == 0 || j + 1 == ny || a == 0 || b == nx),
        );
        // Join each run with the runs of the row above that share a column.
        for j in 1..ny {
            let (mut p, p_end) = (self.row_start[j - 1], self.row_start[j]);
            let (mut q, q_end) = (self.row_start[j], self.row_start[j + 1]);
            while p < p_end && q < q_end {
                let (_, pa, pb) = self.runs[p];
                let (_, qa, qb) = self.runs[q];
                if pa < qb && qa < pb {
                    self.join(p, q);
                }
                if pb <= qb {
                    p += 1;
                } else {
                    q += 1;
                }
            }
        }
        for r in 0..n {
            let root = self.root(r);
            if !self.outside[root] {
                let (j, a, b) = self.runs[r];
                slice[j * nx + a..j * nx + b].fill(true);
            }
        }
    }
}

/// The reference point `knee_centre` of the plan, CT LPS mm.
pub fn knee_centre(plan: &Plan) -> Result<Vector3<f64>> {
    let l = plan.landmarks.get(REFERENCE_LANDMARK).ok_or_else(|| {
        Error::Config(format!(
            "plan has no {REFERENCE_LANDMARK} landmark (the PIT reference point)"
        ))
    })?;
    let p = Vector3::from(l.position_mm);
    if p.iter().all(|v| v.is_finite()) {
        Ok(p)
    } else {
        Err(Error::Config(format!(
            "plan landmark {REFERENCE_LANDMARK} is not finite: {:?}",
            l.position_mm
        )))
    }
}

/// Finds component ids near landmarks and votes; geometry helpers for one CT grid.
struct Locator<'a> {
    geometry: &'a VolumeGeometry,
    index_from_lps: nalgebra::Matrix4<f64>,
    search_mm: f64,
}

impl<'a> Locator<'a> {
    fn new(geometry: &'a VolumeGeometry, search_mm: f64) -> Result<Self> {
        let index_from_lps = geometry
            .lps_from_index
            .try_inverse()
            .filter(|m| m.iter().all(|v| v.is_finite()))
            .ok_or_else(|| Error::Config("CT index → LPS affine is not invertible".into()))?;
        Ok(Locator {
            geometry,
            index_from_lps,
            search_mm,
        })
    }

    /// Component id at `p` or at the nearest labelled voxel within the search radius (ties:
    /// lower linear index); `None` when there is none.
    fn component_near(&self, comps: &Components, p: &Vector3<f64>) -> Option<u32> {
        let dims = self.geometry.dims;
        let c = self.index_from_lps.transform_point(&Point3::from(*p));
        let spacing = self.geometry.spacing_mm();
        let mut best: Option<(f64, usize, u32)> = None;
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for a in 0..3 {
            let r = (self.search_mm / spacing[a]).ceil().max(0.0);
            let l = (c[a] - r).floor().max(0.0);
            let h = (c[a] + r).ceil().min(dims[a] as f64 - 1.0);
            if l.is_nan() || h.is_nan() || l > h {
                return None;
            }
            lo[a] = l as usize;
            hi[a] = h as usize;
        }
        // The voxel holding the landmark counts whatever the radius.
        let own_voxel = [0, 1, 2].map(|a| c[a].round().clamp(0.0, dims[a] as f64 - 1.0) as usize);
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    let l = self.geometry.linear(i, j, k);
                    let id = comps.id_at(i, j, k);
                    if id == 0 {
                        continue;
                    }
                    let q = self.geometry.index_to_lps([i as f64, j as f64, k as f64]);
                    let d = (q.coords - p).norm();
                    let own = [i, j, k] == own_voxel;
                    if (d <= self.search_mm || own)
                        && best.is_none_or(|(bd, bl, _)| d < bd || (d == bd && l < bl))
                    {
                        best = Some((d, l, id));
                    }
                }
            }
        }
        best.map(|(_, _, id)| id)
    }

    /// The component most of `bone`'s landmarks (except the reference) fall in.
    fn vote(&self, plan: &Plan, bone: Bone, comps: &Components) -> Option<u32> {
        let mut votes: BTreeMap<u32, usize> = BTreeMap::new();
        for (name, l) in &plan.landmarks {
            if l.bone != bone || name == REFERENCE_LANDMARK {
                continue;
            }
            let p = Vector3::from(l.position_mm);
            if let Some(id) = self.component_near(comps, &p) {
                *votes.entry(id).or_default() += 1;
            }
        }
        votes
            .into_iter()
            .max_by(|(ia, va), (ib, vb)| {
                va.cmp(vb)
                    .then(comps.sizes[*ia as usize - 1].cmp(&comps.sizes[*ib as usize - 1]))
                    .then(ib.cmp(ia))
            })
            .map(|(id, _)| id)
    }
}

fn bone_name(bone: Bone) -> &'static str {
    match bone {
        Bone::Femur => "femur",
        Bone::Tibia => "tibia",
    }
}

/// Mean position of `bone`'s landmarks other than the reference.
fn landmark_mean(plan: &Plan, bone: Bone) -> Option<Vector3<f64>> {
    let pts: Vec<Vector3<f64>> = plan
        .landmarks
        .iter()
        .filter(|(n, l)| l.bone == bone && n.as_str() != REFERENCE_LANDMARK)
        .map(|(_, l)| Vector3::from(l.position_mm))
        .collect();
    if pts.is_empty() {
        return None;
    }
    Some(pts.iter().sum::<Vector3<f64>>() / pts.len() as f64)
}

/// Segments femur and tibia in `ct` (HU) with the landmarks of `plan` (see the module rules).
/// Refuses a CT whose voxels do not match its dimensions, a plan without `knee_centre`, and a
/// bone that no landmark finds at this threshold (the error names the bone).
pub fn segment_bones(ct: &Volume, plan: &Plan, opts: &SegmentOptions) -> Result<BoneSegmentation> {
    let dims = ct.geometry.dims;
    let n = dims[0] * dims[1] * dims[2];
    if n == 0 || ct.voxels.len() != n {
        return Err(Error::Config(format!(
            "CT holds {} voxels for dimensions {dims:?}",
            ct.voxels.len()
        )));
    }
    // Runs address voxels with u32 rows and columns.
    let limit = opts.max_voxels.min(u32::MAX as usize);
    if n > limit {
        return Err(Error::Config(format!(
            "CT has {n} voxels, above the segmentation limit of {limit}"
        )));
    }
    if !opts.threshold_hu.is_finite() {
        return Err(Error::Config(format!(
            "segmentation threshold {} HU is not finite",
            opts.threshold_hu
        )));
    }
    if !(opts.landmark_search_mm.is_finite() && opts.landmark_search_mm >= 0.0) {
        return Err(Error::Config(format!(
            "landmark search radius {} mm is not a non-negative number",
            opts.landmark_search_mm
        )));
    }
    let reference = knee_centre(plan)?;
    let locator = Locator::new(&ct.geometry, opts.landmark_search_mm)?;

    let comps = components(foreground_runs(ct, opts.threshold_hu, opts.fill_holes));
    let refuse = |bone: Bone, why: &str| {
        Error::Config(format!(
            "segmentation: no {} found at threshold {} HU: {why}",
            bone_name(bone),
            opts.threshold_hu
        ))
    };
    let no_bone = "no bone voxel within the landmark search radius of its landmarks";
    let femur_c = locator
        .vote(plan, Bone::Femur, &comps)
        .ok_or_else(|| refuse(Bone::Femur, no_bone))?;
    let tibia_c = locator
        .vote(plan, Bone::Tibia, &comps)
        .ok_or_else(|| refuse(Bone::Tibia, no_bone))?;

    let mut runs: Vec<LabelRun> = Vec::new();
    let mut used_other = 0usize; // counted pieces that are neither bone
    let split = femur_c == tibia_c;
    if split {
        let fm = landmark_mean(plan, Bone::Femur).ok_or_else(|| refuse(Bone::Femur, no_bone))?;
        let tm = landmark_mean(plan, Bone::Tibia).ok_or_else(|| refuse(Bone::Tibia, no_bone))?;
        let axis = fm - tm;
        if axis.norm() < 1e-6 {
            return Err(Error::Config(
                "segmentation: femur and tibia landmarks coincide; cannot split the joint".into(),
            ));
        }
        let axis = axis.normalize();
        let point = match plan.landmarks.get(PLATEAU_LANDMARK) {
            Some(l) => (reference + Vector3::from(l.position_mm)) / 2.0,
            None => (fm + tm) / 2.0,
        };
        let side = |i: u32, row: u32| {
            let (j, k) = (row as usize % dims[1], row as usize / dims[1]);
            let p = ct.geometry.index_to_lps([f64::from(i), j as f64, k as f64]);
            (p.coords - point).dot(&axis) >= 0.0
        };
        // Each run of the bridged component, cut where it crosses the split plane.
        let (mut above, mut below) = (Vec::new(), Vec::new());
        for (&(row, a, b), &id) in comps.volume.runs.iter().zip(&comps.run_ids) {
            if id != femur_c {
                continue;
            }
            let mut i = a;
            while i < b {
                let up = side(i, row);
                let mut e = i + 1;
                while e < b && side(e, row) == up {
                    e += 1;
                }
                if up { &mut above } else { &mut below }.push((row, i, e));
                i = e;
            }
        }
        for (bone, half, label) in [
            (Bone::Femur, above, LABEL_FEMUR),
            (Bone::Tibia, below, LABEL_TIBIA),
        ] {
            let sub = components(RunVolume::new(dims, half));
            let c = locator.vote(plan, bone, &sub).ok_or_else(|| {
                refuse(
                    bone,
                    "its landmarks find no bone on its side of the joint split",
                )
            })?;
            runs.extend(
                sub.volume
                    .runs
                    .iter()
                    .zip(&sub.run_ids)
                    .filter(|&(_, &id)| id == c)
                    .map(|(&(row, start, end), _)| LabelRun {
                        row,
                        start,
                        end,
                        label,
                    }),
            );
            used_other += sub
                .sizes
                .iter()
                .enumerate()
                .filter(|&(i, &s)| i as u32 + 1 != c && s >= opts.min_component_voxels)
                .count();
        }
        runs.sort_unstable_by_key(|r| (r.row, r.start));
    } else {
        runs.extend(comps.volume.runs.iter().zip(&comps.run_ids).filter_map(
            |(&(row, start, end), &id)| {
                let label = if id == femur_c {
                    LABEL_FEMUR
                } else if id == tibia_c {
                    LABEL_TIBIA
                } else {
                    return None;
                };
                Some(LabelRun {
                    row,
                    start,
                    end,
                    label,
                })
            },
        ));
    }
    let other_components = used_other
        + comps
            .sizes
            .iter()
            .enumerate()
            .filter(|&(i, &s)| {
                let id = i as u32 + 1;
                id != femur_c && id != tibia_c && s >= opts.min_component_voxels
            })
            .count();
    let femur = describe(&runs, LABEL_FEMUR, &ct.geometry, &reference)
        .ok_or_else(|| refuse(Bone::Femur, "its component is empty"))?;
    let tibia = describe(&runs, LABEL_TIBIA, &ct.geometry, &reference)
        .ok_or_else(|| refuse(Bone::Tibia, "its component is empty"))?;
    Ok(BoneSegmentation {
        dims,
        runs,
        threshold_hu: opts.threshold_hu,
        split_at_joint: split,
        femur,
        tibia,
        other_components,
    })
}

/// Descriptor of the voxels labelled `label` (`None` when there are none). Moments are
/// summed run by run in index space in closed form (a run's voxels are consecutive `i`) and
/// mapped to LPS by the grid's affine.
fn describe(
    runs: &[LabelRun],
    label: u8,
    geometry: &VolumeGeometry,
    reference: &Vector3<f64>,
) -> Option<BoneDescriptor> {
    let ny = geometry.dims[1];
    // (mean i of the run, j, k, voxels) of each run.
    let members: Vec<(f64, f64, f64, f64, &LabelRun)> = runs
        .iter()
        .filter(|r| r.label == label && r.end > r.start)
        .map(|r| {
            let (j, k) = (r.row as usize % ny, r.row as usize / ny);
            let len = f64::from(r.end - r.start);
            let i_mean = f64::from(r.start) + (len - 1.0) / 2.0;
            (i_mean, j as f64, k as f64, len, r)
        })
        .collect();
    let voxels: usize = members.iter().map(|m| m.3 as usize).sum();
    if voxels == 0 {
        return None;
    }
    let count = voxels as f64;
    let mu = members
        .iter()
        .map(|&(i, j, k, len, _)| Vector3::new(i, j, k) * len)
        .sum::<Vector3<f64>>()
        / count;
    let mut m2 = Matrix3::zeros();
    for &(i, j, k, len, _) in &members {
        let d = Vector3::new(i, j, k) - mu;
        m2 += d * d.transpose() * len;
        // The spread of i within the run: Σ (i − ī)² over `len` consecutive integers.
        m2[(0, 0)] += (len * len * len - len) / 12.0;
    }
    let lps = geometry
        .lps_from_index
        .fixed_view::<3, 3>(0, 0)
        .into_owned();
    let cov = lps * (m2 / count) * lps.transpose();
    let mean = geometry.index_to_lps([mu.x, mu.y, mu.z]).coords;
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| {
        eig.eigenvalues[b]
            .total_cmp(&eig.eigenvalues[a])
            .then(a.cmp(&b))
    });
    let fix_sign = |v: Vector3<f64>| {
        let big = (0..3)
            .max_by(|&a, &b| v[a].abs().total_cmp(&v[b].abs()).then(b.cmp(&a)))
            .unwrap_or(0);
        if v[big] < 0.0 { -v } else { v }
    };
    let e0 = fix_sign(eig.eigenvectors.column(order[0]).normalize());
    let e1 = fix_sign(eig.eigenvectors.column(order[1]).normalize());
    let e2 = e0.cross(&e1).normalize();
    let axes = [e0, e1, e2];
    // A projection is linear along a run: its extremes are at the run's end voxels.
    let mut extents = [[f64::INFINITY, f64::NEG_INFINITY]; 3];
    for &(_, j, k, _, r) in &members {
        for i in [r.start, r.end - 1] {
            let d = geometry.index_to_lps([f64::from(i), j, k]).coords - mean;
            for (e, a) in extents.iter_mut().zip(&axes) {
                let t = d.dot(a);
                e[0] = e[0].min(t);
                e[1] = e[1].max(t);
            }
        }
    }
    let voxel_ml = geometry
        .lps_from_index
        .fixed_view::<3, 3>(0, 0)
        .determinant()
        .abs()
        / 1000.0;
    Some(BoneDescriptor {
        voxels,
        volume_ml: count * voxel_ml,
        centroid_mm: (mean - reference).into(),
        principal_axes: axes.map(|a| a.into()),
        axis_sd_mm: order.map(|o| eig.eigenvalues[o].max(0.0).sqrt()),
        extents_mm: extents,
    })
}

#[cfg(test)]
pub(crate) mod testkit {
    //! An in-memory synthetic knee CT at a chosen voxel size, with its anatomy and plan.
    use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};

    use crate::geom::Pose;
    use crate::ingest::case::{CASE_FORMAT_VERSION, KneeSide, Plan};
    use crate::ingest::volume::{Modality, Provenance, Volume, VolumeFormat};
    use crate::synth::anatomy::Anatomy;
    use crate::synth::imaging::{CT_RESCALE_INTERCEPT, ct_geometry, ct_stored};

    /// A right knee like `synth::generate` builds it, CT at `spacing_mm` isotropic.
    pub(crate) fn knee_ct(spacing_mm: f64, noise: bool) -> (Anatomy, Plan, Volume) {
        let knee = Point3::new(-95.0, 12.0, -415.0);
        let rot = UnitQuaternion::from_euler_angles(
            0.5f64.to_radians(),
            2.0f64.to_radians(),
            4.0f64.to_radians(),
        );
        let ct_from_anat = Pose::from_parts(Translation3::from(knee.coords), rot);
        let anatomy = Anatomy::standard(KneeSide::Right, ct_from_anat, 1.0);
        let (planes, landmarks) = anatomy.plan(9.0, 8.0, 3.0);
        let plan = Plan {
            format_version: CASE_FORMAT_VERSION,
            frame: "CT_LPS_mm".into(),
            planes,
            landmarks: landmarks.into_iter().collect(),
        };
        // Field of view (anatomical): x ±56, y −54..50, z −72..82 mm.
        let extent = [112.0, 104.0, 154.0];
        let dims = extent.map(|e: f64| (e / spacing_mm).round() as usize);
        let centre = ct_from_anat * Point3::from(Vector3::new(0.0, -2.0, 5.0));
        let geometry = ct_geometry(dims, [spacing_mm; 3], centre);
        let stored = ct_stored(&anatomy, &geometry, 5, noise);
        let voxels = stored
            .iter()
            .map(|&s| (f64::from(s) + CT_RESCALE_INTERCEPT) as f32)
            .collect();
        let ct = Volume {
            geometry,
            voxels,
            modality: Modality::Ct,
            provenance: Provenance {
                format: VolumeFormat::Nifti1,
                sources: Vec::new(),
                series_uid: None,
                transfer_syntax: None,
                warnings: Vec::new(),
                skipped: Vec::new(),
            },
        };
        (anatomy, plan, ct)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::anatomy::Structure;

    /// Voxel-centre fraction of the CT grid inside `s`, with its centroid (CT LPS).
    fn truth(
        a: &crate::synth::anatomy::Anatomy,
        g: &VolumeGeometry,
        s: Structure,
    ) -> (Vec<bool>, Vector3<f64>) {
        let anat_from_ct = a.ct_from_anat.inverse();
        let [nx, ny, nz] = g.dims;
        let mut inside = vec![false; g.len()];
        let mut sum = Vector3::zeros();
        let mut count = 0.0;
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let p = g.index_to_lps([i as f64, j as f64, k as f64]);
                    if a.structure_sdf(s, &(anat_from_ct * p).coords) < 0.0 {
                        inside[g.linear(i, j, k)] = true;
                        sum += p.coords;
                        count += 1.0;
                    }
                }
            }
        }
        (inside, sum / count)
    }

    /// Mean, covariance and axis extents voxel by voxel, as the run sums must give them.
    #[test]
    fn run_moments_equal_voxel_by_voxel_moments() {
        let (_, plan, ct) = testkit::knee_ct(2.0, true);
        let seg = segment_bones(&ct, &plan, &SegmentOptions::default()).unwrap();
        let labels = seg.labels();
        let reference = knee_centre(&plan).unwrap();
        let g = &ct.geometry;
        let [nx, ny, _] = g.dims;
        for (label, d) in [(LABEL_FEMUR, &seg.femur), (LABEL_TIBIA, &seg.tibia)] {
            let pts: Vec<Vector3<f64>> = (0..labels.len())
                .filter(|&l| labels[l] == label)
                .map(|l| {
                    let (i, j, k) = (l % nx, (l / nx) % ny, l / (nx * ny));
                    g.index_to_lps([i as f64, j as f64, k as f64]).coords
                })
                .collect();
            assert_eq!(pts.len(), d.voxels);
            let mean = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
            assert!((mean - reference - Vector3::from(d.centroid_mm)).norm() < 1e-9);
            let cov = pts
                .iter()
                .map(|p| (p - mean) * (p - mean).transpose())
                .sum::<Matrix3<f64>>()
                / pts.len() as f64;
            for (a, sd) in d.principal_axes.iter().zip(d.axis_sd_mm) {
                let a = Vector3::from(*a);
                assert!(((a.transpose() * cov * a)[0].sqrt() - sd).abs() < 1e-6);
            }
            for (a, e) in d.principal_axes.iter().zip(d.extents_mm) {
                let t: Vec<f64> = pts
                    .iter()
                    .map(|p| (p - mean).dot(&Vector3::from(*a)))
                    .collect();
                let (lo, hi) = t
                    .iter()
                    .fold((f64::MAX, f64::MIN), |(l, h), &v| (l.min(v), h.max(v)));
                assert!(
                    (lo - e[0]).abs() < 1e-9 && (hi - e[1]).abs() < 1e-9,
                    "{e:?} vs {lo} {hi}"
                );
            }
        }
    }

    #[test]
    fn descriptors_match_the_analytic_knee() {
        let (anatomy, plan, ct) = testkit::knee_ct(1.2, true);
        let seg = segment_bones(&ct, &plan, &SegmentOptions::default()).unwrap();
        let reference = knee_centre(&plan).unwrap();
        let voxel_ml = 1.2f64.powi(3) / 1000.0;
        let labels = seg.labels();
        assert_eq!(labels.len(), ct.voxels.len());
        assert!(!seg.split_at_joint);
        let labelled = labels.iter().filter(|&&l| l != 0).count();
        assert_eq!(labelled, seg.femur.voxels + seg.tibia.voxels);
        for (s, label, d) in [
            (Structure::Femur, LABEL_FEMUR, &seg.femur),
            (Structure::Tibia, LABEL_TIBIA, &seg.tibia),
        ] {
            let (inside, c) = truth(&anatomy, &ct.geometry, s);
            let want = c - reference;
            let err = (Vector3::from(d.centroid_mm) - want).norm();
            let truth_ml = inside.iter().filter(|&&b| b).count() as f64 * voxel_ml;
            let hits = labels
                .iter()
                .zip(&inside)
                .filter(|&(&l, &b)| l == label && b)
                .count();
            let dice =
                2.0 * hits as f64 / (d.voxels + inside.iter().filter(|&&b| b).count()) as f64;
            println!(
                "{s:?}: centroid error {err:.2} mm, volume {:.1} ml vs truth {truth_ml:.1} ml, \
                 dice {dice:.3}, axes {:?}, sd {:?}",
                d.volume_ml, d.principal_axes, d.axis_sd_mm
            );
            assert!(err < 2.0, "{s:?} centroid off by {err} mm");
            assert!((d.volume_ml / truth_ml - 1.0).abs() < 0.08, "{s:?} volume");
            assert!(dice > 0.93, "{s:?} dice {dice}");
            // The long axis runs along the leg (CT z), right-handed frame.
            let a0 = Vector3::from(d.principal_axes[0]);
            assert!(a0.z.abs() > 0.9, "{s:?} long axis {a0:?}");
            let m = Matrix3::from_columns(&d.principal_axes.map(Vector3::from));
            assert!((m.determinant() - 1.0).abs() < 1e-9);
            for (e, sd) in d.extents_mm.iter().zip(d.axis_sd_mm) {
                assert!(e[0] < -sd && e[1] > sd, "{e:?} vs sd {sd}");
            }
        }
        // The patella and fibula are neither femur nor tibia, and they are counted as other.
        for s in [Structure::Patella, Structure::Fibula] {
            let (inside, _) = truth(&anatomy, &ct.geometry, s);
            let n = inside.iter().filter(|&&b| b).count();
            let labelled = labels
                .iter()
                .zip(&inside)
                .filter(|&(&l, &b)| l != 0 && b)
                .count();
            println!("{s:?}: {labelled} of {n} voxels labelled as femur/tibia");
            assert!(n > 1000 && labelled == 0, "{s:?}: {labelled} of {n}");
        }
        assert!(seg.other_components >= 2, "{}", seg.other_components);
        // Deterministic.
        let again = segment_bones(&ct, &plan, &SegmentOptions::default()).unwrap();
        assert_eq!(again, seg);
    }

    #[test]
    fn a_bridged_joint_is_split_at_the_joint_plane() {
        let (anatomy, plan, mut ct) = testkit::knee_ct(1.5, false);
        // A bony bridge (osteophyte) through the joint space at the medial condyle.
        let ct_from_anat = anatomy.ct_from_anat;
        let inv = ct.geometry.lps_from_index.try_inverse().unwrap();
        for z in -12..=12 {
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let p = ct_from_anat
                    * Point3::new(21.0 + dx as f64 * 1.5, 6.0 + dy as f64 * 1.5, z as f64);
                let c = inv.transform_point(&p);
                let l = ct.geometry.linear(
                    c.x.round() as usize,
                    c.y.round() as usize,
                    c.z.round() as usize,
                );
                ct.voxels[l] = 1200.0;
            }
        }
        let seg = segment_bones(&ct, &plan, &SegmentOptions::default()).unwrap();
        assert!(seg.split_at_joint);
        let reference = knee_centre(&plan).unwrap();
        for (s, d) in [
            (Structure::Femur, &seg.femur),
            (Structure::Tibia, &seg.tibia),
        ] {
            let (_, c) = truth(&anatomy, &ct.geometry, s);
            let err = (Vector3::from(d.centroid_mm) - (c - reference)).norm();
            println!("split {s:?}: centroid error {err:.2} mm");
            assert!(err < 2.5, "{s:?} {err}");
        }
    }

    #[test]
    fn refuses_a_threshold_that_leaves_no_bone_and_a_plan_without_reference() {
        let (_, mut plan, ct) = testkit::knee_ct(3.0, false);
        let opts = SegmentOptions {
            threshold_hu: 3000.0,
            ..Default::default()
        };
        let e = segment_bones(&ct, &plan, &opts).unwrap_err().to_string();
        assert!(e.contains("no femur found at threshold 3000 HU"), "{e}");
        // Only the tibia missing: its landmarks moved far from any bone.
        let mut far = plan.clone();
        for l in far.landmarks.values_mut() {
            if l.bone == Bone::Tibia {
                l.position_mm = [1e4, 1e4, 1e4];
            }
        }
        let e = segment_bones(&ct, &far, &SegmentOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("no tibia found"), "{e}");
        let nan = SegmentOptions {
            threshold_hu: f32::NAN,
            ..Default::default()
        };
        assert!(segment_bones(&ct, &plan, &nan).is_err());
        plan.landmarks.remove(REFERENCE_LANDMARK);
        let e = segment_bones(&ct, &plan, &SegmentOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("knee_centre"), "{e}");
        let mut short = ct.clone();
        short.voxels.pop();
        assert!(segment_bones(&short, &plan, &SegmentOptions::default()).is_err());
    }

    /// The pixel flood fill the run-based hole filling replaced, as the reference.
    fn fill_holes_by_flood(mask: &mut [bool], nx: usize, ny: usize) {
        let mut outside = vec![false; nx * ny];
        let mut stack = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                if (i == 0 || j == 0 || i + 1 == nx || j + 1 == ny) && !mask[i + nx * j] {
                    outside[i + nx * j] = true;
                    stack.push(i + nx * j);
                }
            }
        }
        while let Some(l) = stack.pop() {
            let (i, j) = (l % nx, l / nx);
            let mut next = Vec::new();
            if i > 0 {
                next.push(l - 1);
            }
            if i + 1 < nx {
                next.push(l + 1);
            }
            if j > 0 {
                next.push(l - nx);
            }
            if j + 1 < ny {
                next.push(l + nx);
            }
            for n in next {
                if !mask[n] && !outside[n] {
                    outside[n] = true;
                    stack.push(n);
                }
            }
        }
        for (m, o) in mask.iter_mut().zip(&outside) {
            *m = *m || !*o;
        }
    }

    #[test]
    fn run_based_hole_filling_equals_a_flood_fill_on_random_slices() {
        let mut rng = 0x9E3779B97F4A7C15u64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        let mut filled_any = 0;
        for trial in 0..300 {
            let (nx, ny) = (1 + (next() % 23) as usize, 1 + (next() % 19) as usize);
            let density = 30 + (trial % 50) as u64;
            let mask: Vec<bool> = (0..nx * ny).map(|_| next() % 100 < density).collect();
            let mut want = mask.clone();
            fill_holes_by_flood(&mut want, nx, ny);
            let mut got = mask.clone();
            fill_slice_holes(&mut got, [nx, ny, 1]);
            assert_eq!(got, want, "{nx}×{ny} trial {trial}");
            filled_any += (got != mask) as usize;
        }
        assert!(filled_any > 20, "{filled_any}");
    }

    #[test]
    fn components_and_hole_filling_on_a_toy_grid() {
        // Two 6-separated blobs and one diagonal neighbour (not 6-connected).
        let dims = [5, 4, 3];
        let mut m = vec![false; 60];
        let g = VolumeGeometry::axis_aligned(dims, [1.0; 3], [0.0; 3]);
        for (i, j, k) in [(0, 0, 0), (1, 0, 0), (1, 1, 0), (3, 3, 2), (4, 2, 1)] {
            m[g.linear(i, j, k)] = true;
        }
        let c = components(RunVolume::from_mask(&m, dims));
        assert_eq!(c.sizes, vec![3, 1, 1]);
        assert_eq!(c.id_at(1, 1, 0), 1);
        assert_eq!(c.id_at(4, 2, 1), 2);
        assert_eq!(c.id_at(3, 3, 2), 3);
        assert_eq!(c.id_at(2, 2, 2), 0);
        // A ring with a hole in a slice is filled; an open notch is not.
        let dims = [5, 5, 1];
        let g = VolumeGeometry::axis_aligned(dims, [1.0; 3], [0.0; 3]);
        let mut m = vec![false; 25];
        for (i, j) in [
            (1, 1),
            (2, 1),
            (3, 1),
            (1, 2),
            (3, 2),
            (1, 3),
            (2, 3),
            (3, 3),
        ] {
            m[g.linear(i, j, 0)] = true;
        }
        let mut filled = m.clone();
        fill_slice_holes(&mut filled, dims);
        assert!(filled[g.linear(2, 2, 0)]);
        m[g.linear(2, 3, 0)] = false;
        let mut open = m.clone();
        fill_slice_holes(&mut open, dims);
        assert_eq!(open, m);
    }
}
