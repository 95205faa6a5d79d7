//! Shared geometry: rigid transforms named `<to>_from_<from>`, and the voxel→patient
//! geometry of a volume. Positions are millimetres; patient space is DICOM LPS.

use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A rigid transform in millimetres.
pub type Pose = Isometry3<f64>;

/// A rigid transform as stored in JSON: a row-major 4×4 matrix, millimetres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct RigidJson(pub [[f64; 4]; 4]);

impl RigidJson {
    /// Row-major matrix of `pose`.
    pub fn from_pose(pose: &Pose) -> Self {
        let m = pose.to_homogeneous();
        let mut rows = [[0.0; 4]; 4];
        for (r, row) in rows.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = m[(r, c)];
            }
        }
        RigidJson(rows)
    }

    /// The matrix as nalgebra `Matrix4`.
    pub fn matrix(&self) -> Matrix4<f64> {
        Matrix4::from_fn(|r, c| self.0[r][c])
    }

    /// Checks the matrix is a proper rigid transform (orthonormal rotation, det +1, last row
    /// `0 0 0 1`) within `tol`, and returns it as a [`Pose`]; the error says what failed.
    pub fn to_pose(&self, tol: f64) -> Result<Pose, String> {
        let m = self.matrix();
        if m.iter().any(|v| !v.is_finite()) {
            return Err("matrix has a non-finite entry".into());
        }
        let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > tol {
            return Err(format!("last row is {last:?}, expected [0, 0, 0, 1]"));
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
        if ortho > tol {
            return Err(format!(
                "rotation is not orthonormal (max |RᵀR − I| = {ortho:.3e})"
            ));
        }
        let det = r.determinant();
        if (det - 1.0).abs() > tol {
            return Err(format!(
                "rotation determinant is {det:.6}, expected +1 (a reflection?)"
            ));
        }
        let rot = UnitQuaternion::from_matrix(&r);
        let t = Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        Ok(Isometry3::from_parts(t, rot))
    }
}

/// Where a volume's voxels are: dimensions and the 4×4 index→patient (LPS, mm) affine that
/// maps voxel centre `(i, j, k)` to a patient point. Column 0 is the step along `i` (the
/// fastest-varying index, DICOM columns), column 1 along `j` (rows), column 2 along `k`
/// (slices), column 3 the centre of voxel `(0, 0, 0)`.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeGeometry {
    /// Voxels along `i`, `j`, `k`.
    pub dims: [usize; 3],
    /// Index → LPS millimetres.
    pub lps_from_index: Matrix4<f64>,
}

impl VolumeGeometry {
    /// An axis-aligned geometry from spacing and the centre of the first voxel.
    pub fn axis_aligned(dims: [usize; 3], spacing_mm: [f64; 3], origin_lps_mm: [f64; 3]) -> Self {
        let mut m = Matrix4::identity();
        for a in 0..3 {
            m[(a, a)] = spacing_mm[a];
            m[(a, 3)] = origin_lps_mm[a];
        }
        VolumeGeometry {
            dims,
            lps_from_index: m,
        }
    }

    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// True when a dimension is zero.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Spacing along `i`, `j`, `k` in mm (column norms of the affine).
    pub fn spacing_mm(&self) -> [f64; 3] {
        let m = &self.lps_from_index;
        [0, 1, 2].map(|c| m.fixed_view::<3, 1>(0, c).norm())
    }

    /// Unit direction of index axis `axis` in LPS.
    pub fn direction(&self, axis: usize) -> Vector3<f64> {
        self.lps_from_index.fixed_view::<3, 1>(0, axis).normalize()
    }

    /// Patient point of a (possibly fractional) voxel index.
    pub fn index_to_lps(&self, ijk: [f64; 3]) -> Point3<f64> {
        let v = self.lps_from_index * nalgebra::Vector4::new(ijk[0], ijk[1], ijk[2], 1.0);
        Point3::new(v.x, v.y, v.z)
    }

    /// Linear index of voxel `(i, j, k)` in i-fastest order.
    pub fn linear(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    /// The NIfTI (RAS) affine of this geometry: the first two rows negated.
    pub fn ras_from_index(&self) -> Matrix4<f64> {
        let mut m = self.lps_from_index;
        for c in 0..4 {
            m[(0, c)] = -m[(0, c)];
            m[(1, c)] = -m[(1, c)];
        }
        m
    }
}

/// A rotation about a unit axis by `angle_deg`, as a pose with no translation.
pub fn rotation_deg(axis: Vector3<f64>, angle_deg: f64) -> Pose {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(
            &nalgebra::Unit::new_normalize(axis),
            angle_deg.to_radians(),
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_json_round_trip_and_refusals() {
        let p = Isometry3::new(Vector3::new(1.0, -2.0, 3.5), Vector3::new(0.1, 0.2, -0.3));
        let back = RigidJson::from_pose(&p).to_pose(1e-9).unwrap();
        assert!((back.to_homogeneous() - p.to_homogeneous()).abs().max() < 1e-12);

        let mut mirror = RigidJson::from_pose(&Pose::identity());
        mirror.0[0][0] = -1.0;
        assert!(mirror.to_pose(1e-6).unwrap_err().contains("determinant"));
        let mut scaled = RigidJson::from_pose(&Pose::identity());
        scaled.0[1][1] = 1.01;
        assert!(scaled.to_pose(1e-6).unwrap_err().contains("orthonormal"));
    }

    #[test]
    fn ras_negates_x_and_y() {
        let g = VolumeGeometry::axis_aligned([4, 4, 4], [0.7, 0.7, 1.0], [-90.0, 10.0, -420.0]);
        let lps = g.index_to_lps([1.0, 2.0, 3.0]);
        let ras = g.ras_from_index() * nalgebra::Vector4::new(1.0, 2.0, 3.0, 1.0);
        assert_eq!((ras.x, ras.y, ras.z), (-lps.x, -lps.y, lps.z));
    }
}
