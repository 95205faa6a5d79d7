//! The preoperative side of a case: CT (DICOM series or NIfTI), optional registered MR,
//! the validated plan and registration → [`Preop`], the input of the PIT tokens.

use std::path::Path;

use nalgebra::{Point3, Vector3};
use serde::Serialize;

use super::case::{PLANE_IDS, Plan, RegisteredTransform, Registration, read_json};
use super::case_streams::Case;
use super::dicom::{DicomSeriesReader, read_dicom_series};
use super::volume::{Modality, Volume};
use crate::error::{Error, Result};
use crate::geom::{Pose, VolumeGeometry};

/// Tolerances of the plan and registration checks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreopTolerances {
    /// |‖n‖ − 1| allowed for plane normals and cut directions.
    pub unit_vector: f64,
    /// Orthonormality and determinant tolerance of rigid transforms.
    pub rigid: f64,
    /// Distance of a plane's entry point from the plane, mm.
    pub on_plane_mm: f64,
}

impl Default for PreopTolerances {
    fn default() -> Self {
        PreopTolerances {
            unit_vector: 1e-6,
            rigid: 1e-6,
            on_plane_mm: 1e-3,
        }
    }
}

/// `plan.json`, checked: the six planes once each, unit normals and cut directions in the
/// plane, entry points on the plane, and finite numbers everywhere.
pub fn read_plan(path: &Path, tol: &PreopTolerances) -> Result<Plan> {
    let plan: Plan = read_json(path)?;
    validate_plan(path, &plan, tol)?;
    Ok(plan)
}

fn validate_plan(path: &Path, plan: &Plan, tol: &PreopTolerances) -> Result<()> {
    let bad = |what: String| Err(Error::invalid(path, what));
    if plan.frame != "CT_LPS_mm" {
        return bad(format!(
            "frame is {:?}; arthrocut reads plans in \"CT_LPS_mm\"",
            plan.frame
        ));
    }
    let mut ids: Vec<&str> = plan.planes.iter().map(|p| p.id.as_str()).collect();
    ids.sort_unstable();
    let mut want = PLANE_IDS.to_vec();
    want.sort_unstable();
    if ids != want {
        return bad(format!(
            "planes are {ids:?}; expected each of {PLANE_IDS:?} exactly once"
        ));
    }
    for p in &plan.planes {
        let finite = p
            .normal
            .iter()
            .chain(&p.entry_mm)
            .chain(&p.cut_direction)
            .all(|v| v.is_finite())
            && [p.offset_mm, p.resection_mm, p.cut_depth_mm]
                .iter()
                .all(|v| v.is_finite());
        if !finite {
            return bad(format!("plane {}: a value is not a finite number", p.id));
        }
        let n = Vector3::from(p.normal);
        let d = Vector3::from(p.cut_direction);
        if (n.norm() - 1.0).abs() > tol.unit_vector {
            return bad(format!(
                "plane {}: normal {:?} has length {:.9}, not 1",
                p.id,
                p.normal,
                n.norm()
            ));
        }
        if (d.norm() - 1.0).abs() > tol.unit_vector {
            return bad(format!(
                "plane {}: cut_direction has length {:.9}, not 1",
                p.id,
                d.norm()
            ));
        }
        if n.dot(&d).abs() > 1e-6 {
            return bad(format!(
                "plane {}: cut_direction is not in the plane (n·d = {:.3e})",
                p.id,
                n.dot(&d)
            ));
        }
        let off = n.dot(&Vector3::from(p.entry_mm)) - p.offset_mm;
        if off.abs() > tol.on_plane_mm {
            return bad(format!(
                "plane {}: entry point is {off:.4} mm off the plane",
                p.id
            ));
        }
        if let Some(w) = &p.window
            && let Err(e) = w.check()
        {
            return bad(format!("plane {}: {e}", p.id));
        }
        if p.resection_mm < 0.0 || p.cut_depth_mm <= 0.0 {
            return bad(format!(
                "plane {}: resection_mm must be ≥ 0 and cut_depth_mm > 0",
                p.id
            ));
        }
    }
    for (name, l) in &plan.landmarks {
        if !l.position_mm.iter().all(|v| v.is_finite()) {
            return bad(format!("landmark {name}: position is not finite"));
        }
    }
    Ok(())
}

/// `registration.json`, checked: every transform a proper rigid motion within `tol.rigid`.
pub fn read_registration(path: &Path, tol: &PreopTolerances) -> Result<Registration> {
    let reg: Registration = read_json(path)?;
    let check = |name: &str, t: &RegisteredTransform| -> Result<Pose> {
        if !(t.rms_mm.is_finite() && t.rms_mm >= 0.0) {
            return Err(Error::invalid(
                path,
                format!("{name}.rms_mm must be a finite number ≥ 0"),
            ));
        }
        t.matrix
            .to_pose(tol.rigid)
            .map_err(|why| Error::invalid(path, format!("{name}.matrix: {why}")))
    };
    check("femur_marker_from_ct", &reg.femur_marker_from_ct)?;
    check("tibia_marker_from_ct", &reg.tibia_marker_from_ct)?;
    check("blade_from_ee_marker", &reg.blade_from_ee_marker)?;
    if let Some(t) = &reg.robot_base_from_tracker {
        check("robot_base_from_tracker", t)?;
    }
    if let Some(t) = &reg.ct_from_mr {
        check("ct_from_mr", t)?;
    }
    if let Some(t) = &reg.camera_from_tracker {
        check("camera_from_tracker", t)?;
    }
    Ok(reg)
}

/// Whether an LPS point lies inside the volume (voxel centres ± half a voxel).
pub fn contains(geometry: &VolumeGeometry, lps_mm: [f64; 3]) -> bool {
    let Some(inv) = geometry.lps_from_index.try_inverse() else {
        return false;
    };
    let p = inv.transform_point(&Point3::from(lps_mm));
    (0..3).all(|a| p[a] >= -0.5 && p[a] <= geometry.dims[a] as f64 - 0.5)
}

/// How the MR relates to the CT.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MrStatus {
    /// The case has no MR.
    Absent,
    /// `registration.json` has `ct_from_mr`: the MR can be fused with the CT.
    Registered,
    /// An MR without `ct_from_mr`: reported, not fused.
    Unregistered,
}

/// The validated preoperative inputs of a case.
#[derive(Debug, Clone)]
pub struct Preop {
    /// The CT, HU.
    pub ct: Volume,
    /// The MR in its own frame, when the case has one.
    pub mr: Option<Volume>,
    /// Whether the MR is registered to the CT.
    pub mr_status: MrStatus,
    /// The plan (CT LPS mm).
    pub plan: Plan,
    /// Registration and calibrations.
    pub registration: Registration,
}

/// How a case's imaging is read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PreopOptions {
    /// The DICOM series reader (series choice, spacing policy, limits).
    pub dicom: DicomSeriesReader,
    /// Plan and registration tolerances.
    pub tolerances: PreopTolerances,
}

/// Largest voxel magnitude a CT (HU, up to about 3·10⁴ with metal) or an MR (arbitrary units)
/// holds after rescaling; beyond it the rescale values are wrong (a RescaleSlope of 1e308).
pub const MAX_VOXEL_MAGNITUDE: f32 = 1e7;

/// Refuses a volume whose rescaled values no scanner writes (infinite, or above
/// [`MAX_VOXEL_MAGNITUDE`]): every PIT image of it would be garbage. NaN (NIfTI background)
/// is allowed.
pub fn check_voxel_range(v: &Volume) -> Result<()> {
    use rayon::prelude::*;
    let worst = v
        .voxels
        .par_chunks(1 << 16)
        .map(|c| {
            c.iter()
                .filter(|x| !x.is_nan())
                .fold(0f32, |m, x| m.max(x.abs()))
        })
        .reduce(|| 0.0, f32::max);
    if worst > MAX_VOXEL_MAGNITUDE {
        let src = v.provenance.sources.first().cloned().unwrap_or_default();
        return Err(Error::invalid(
            &src,
            format!(
                "{:?} voxel values reach {worst:e} after rescaling, beyond any scanner's range \
                 ({MAX_VOXEL_MAGNITUDE:e}): check RescaleSlope/RescaleIntercept (DICOM) or \
                 scl_slope/scl_inter (NIfTI)",
                v.modality
            ),
        ));
    }
    Ok(())
}

/// Reads a volume from a DICOM folder or a NIfTI file (by what `src` is).
pub fn read_volume(src: &Path, dicom: &DicomSeriesReader) -> Result<Volume> {
    if src.is_dir() {
        read_dicom_series(src, dicom)
    } else {
        super::nifti::read_nifti(src, &dicom.limits)
    }
}

/// Reads and validates the preoperative inputs of `case`: the CT from its DICOM series when
/// the case has one (else its NIfTI), the MR, plan and registration; every landmark must lie
/// inside the CT.
pub fn read_preop(case: &Case, options: &PreopOptions) -> Result<Preop> {
    let (plan, registration) = read_plan_and_registration(case, options)?;
    read_preop_with(case, options, plan, registration)
}

/// The plan and the registration of `case`, each validated on its own (the small inputs the
/// aligner needs, read before the volumes so alignment need not wait for them).
pub fn read_plan_and_registration(
    case: &Case,
    options: &PreopOptions,
) -> Result<(Plan, Registration)> {
    let m = &case.manifest;
    let plan = read_plan(&case.path(&m.files.plan), &options.tolerances)?;
    let registration = read_registration(&case.path(&m.files.registration), &options.tolerances)?;
    Ok((plan, registration))
}

/// [`read_preop`] with the plan and registration already read: the volumes, then the plan's
/// landmarks and entry points checked against the CT.
pub fn read_preop_with(
    case: &Case,
    options: &PreopOptions,
    plan: Plan,
    registration: Registration,
) -> Result<Preop> {
    let m = &case.manifest;
    let toml = case.path("case.toml");
    let mut dicom = options.dicom.clone();
    if dicom.modality.is_none() {
        dicom.modality = Some("CT".into());
    }
    let choice = m.imaging.clone().unwrap_or_default();
    if choice.ct_series_uid.is_some() {
        dicom.series_uid = choice.ct_series_uid.clone();
        dicom.stack = choice.ct_stack;
    }
    let mut mr_dicom = options.dicom.clone();
    mr_dicom.modality = Some("MR".into());
    mr_dicom.series_uid = choice.mr_series_uid.clone();
    mr_dicom.stack = choice.mr_stack;
    let (ct, mr) = rayon::join(
        || -> Result<Volume> {
            let mut ct = match (&m.files.ct_dicom, &m.files.ct_nifti) {
                (Some(dir), _) => read_dicom_series(&case.path(dir), &dicom)?,
                (None, Some(nii)) => super::nifti::read_nifti(&case.path(nii), &dicom.limits)?,
                (None, None) => {
                    return Err(Error::invalid(
                        &toml,
                        "files: neither ct_dicom nor ct_nifti is set: build and tokenize need \
                         the CT (the PIT's key views and shape context are cut from it); \
                         inspect works without it",
                    ));
                }
            };
            if ct.modality == Modality::Unknown {
                ct.modality = Modality::Ct;
            }
            check_voxel_range(&ct)?;
            Ok(ct)
        },
        || -> Result<Option<Volume>> {
            let mut mr = match (&m.files.mr_dicom, &m.files.mr_nifti) {
                (Some(dir), _) => read_dicom_series(&case.path(dir), &mr_dicom)?,
                (None, Some(nii)) => {
                    super::nifti::read_nifti(&case.path(nii), &options.dicom.limits)?
                }
                (None, None) => return Ok(None),
            };
            if mr.modality == Modality::Unknown {
                mr.modality = Modality::Mr;
            }
            check_voxel_range(&mr)?;
            Ok(Some(mr))
        },
    );
    let (ct, mr) = (ct?, mr?);
    let plan_path = case.path(&m.files.plan);
    for (name, l) in &plan.landmarks {
        if !contains(&ct.geometry, l.position_mm) {
            return Err(Error::invalid(
                &plan_path,
                format!(
                    "landmark {name} at {:?} mm (LPS) lies outside the CT volume",
                    l.position_mm
                ),
            ));
        }
    }
    for p in &plan.planes {
        if !contains(&ct.geometry, p.entry_mm) {
            return Err(Error::invalid(
                &plan_path,
                format!(
                    "plane {}: entry point {:?} mm (LPS) lies outside the CT volume",
                    p.id, p.entry_mm
                ),
            ));
        }
    }
    let mr_status = match (&mr, &registration.ct_from_mr) {
        (None, _) => MrStatus::Absent,
        (Some(_), Some(_)) => MrStatus::Registered,
        (Some(_), None) => MrStatus::Unregistered,
    };
    Ok(Preop {
        ct,
        mr,
        mr_status,
        plan,
        registration,
    })
}
