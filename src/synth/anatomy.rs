//! An analytic knee: distal femur, proximal tibia, patella and fibula built from ellipsoids
//! and capsules, with the six planned resection planes and the landmarks placed on that
//! anatomy. The same description voxelizes the CT/MR and ray-casts the RGB-D frames, so all
//! modalities agree by construction.
//!
//! Shapes live in a per-knee *anatomical frame* (origin at the knee centre, `x` toward the
//! patient's left, `y` posterior, `z` superior along the femoral mechanical axis, mm); the
//! CT frame (LPS) is `ct_from_anat`, a proper rigid transform.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geom::Pose;
use crate::ingest::case::{Bone, KneeSide, Landmark, PlannedPlane};

/// Which structure a shape belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Structure {
    /// Femur (moves with the femur marker).
    Femur,
    /// Tibia (moves with the tibia marker).
    Tibia,
    /// Patella (everted out of the field during surgery).
    Patella,
    /// Fibula (moves with the tibia).
    Fibula,
}

impl Structure {
    /// All structures, in label order.
    pub const ALL: [Structure; 4] = [
        Structure::Femur,
        Structure::Tibia,
        Structure::Patella,
        Structure::Fibula,
    ];

    /// The tracked bone that carries this structure in surgery (`None`: out of the field).
    pub fn carried_by(self) -> Option<Bone> {
        match self {
            Structure::Femur => Some(Bone::Femur),
            Structure::Tibia | Structure::Fibula => Some(Bone::Tibia),
            Structure::Patella => None,
        }
    }
}

/// One convex primitive in the anatomical frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Shape {
    /// Axis-aligned ellipsoid.
    Ellipsoid {
        /// Centre, mm.
        centre: [f64; 3],
        /// Semi-axes along x, y, z, mm.
        radii: [f64; 3],
    },
    /// Segment `a`–`b` swept by a sphere.
    Capsule {
        /// First end, mm.
        a: [f64; 3],
        /// Second end, mm.
        b: [f64; 3],
        /// Radius, mm.
        radius: f64,
    },
}

/// A primitive with the structure it belongs to and whether it holds a marrow cavity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Part {
    /// Owning structure.
    pub structure: Structure,
    /// Geometry.
    pub shape: Shape,
    /// Shaft parts have fatty marrow inside the cortex instead of cancellous bone.
    pub shaft: bool,
}

/// The tissue classes the CT and MR are built from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Tissue {
    /// Outside the body.
    Air,
    /// Subcutaneous fat.
    Fat,
    /// Muscle and other soft tissue.
    Muscle,
    /// Articular cartilage and joint fluid.
    Cartilage,
    /// Cortical bone shell.
    Cortical,
    /// Cancellous (trabecular) bone.
    Cancellous,
    /// Fatty marrow of the shafts.
    Marrow,
}

/// The knee: shapes, soft-tissue envelope and where it sits in the CT.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Anatomy {
    /// Operated side; mirrors medial/lateral.
    pub side: KneeSide,
    /// CT (LPS) from anatomical frame.
    #[serde(with = "pose_json")]
    pub ct_from_anat: Pose,
    /// Bone primitives.
    pub parts: Vec<Part>,
    /// Cortical shell thickness, mm.
    pub cortex_mm: f64,
    /// Soft-tissue envelope: elliptic cylinder along z, semi-axes (x, y), mm.
    pub leg_radii_mm: [f64; 2],
    /// Subcutaneous fat thickness, mm.
    pub fat_mm: f64,
    /// Where the tibia flexes about the femur: a point on the flexion (x) axis, anatomical mm.
    pub flexion_centre: [f64; 3],
}

/// JSON form of a pose: a row-major 4×4 matrix.
pub mod pose_json {
    use crate::geom::{Pose, RigidJson};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// Serialise as a row-major matrix.
    pub fn serialize<S: Serializer>(p: &Pose, s: S) -> Result<S::Ok, S::Error> {
        RigidJson::from_pose(p).serialize(s)
    }

    /// Parse a row-major matrix (must be rigid).
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Pose, D::Error> {
        RigidJson::deserialize(d)?
            .to_pose(1e-6)
            .map_err(serde::de::Error::custom)
    }
}

fn v(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

impl Shape {
    /// Signed distance (approximate inside ellipsoids, exact near their surface), mm.
    pub fn sdf(&self, p: &Vector3<f64>) -> f64 {
        match *self {
            Shape::Ellipsoid { centre, radii } => {
                let q = p - v(centre);
                let r = v(radii);
                let k0 = q.component_div(&r).norm();
                let k1 = q.component_div(&r.component_mul(&r)).norm();
                if k1 < 1e-12 {
                    -r.min()
                } else {
                    k0 * (k0 - 1.0) / k1
                }
            }
            Shape::Capsule { a, b, radius } => {
                let (a, b) = (v(a), v(b));
                let pa = p - a;
                let ba = b - a;
                let h = (pa.dot(&ba) / ba.dot(&ba)).clamp(0.0, 1.0);
                (pa - ba * h).norm() - radius
            }
        }
    }

    /// First hit `t ≥ 0` of the ray `o + t·d` (|d| = 1) and the outward normal there.
    pub fn intersect(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, Vector3<f64>)> {
        match *self {
            Shape::Ellipsoid { centre, radii } => {
                let r = v(radii);
                let oc = (o - v(centre)).component_div(&r);
                let dd = d.component_div(&r);
                let a = dd.dot(&dd);
                let b = oc.dot(&dd);
                let c = oc.dot(&oc) - 1.0;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let t = if (-b - sq) / a >= 0.0 {
                    (-b - sq) / a
                } else {
                    (-b + sq) / a
                };
                if t < 0.0 {
                    return None;
                }
                let hit = o + d * t - v(centre);
                let n = hit.component_div(&r.component_mul(&r)).normalize();
                Some((t, n))
            }
            Shape::Capsule { a, b, radius } => {
                // Inigo Quilez's ray–capsule intersection.
                let (pa, pb) = (v(a), v(b));
                let ba = pb - pa;
                let oa = o - pa;
                let baba = ba.dot(&ba);
                let bard = ba.dot(d);
                let baoa = ba.dot(&oa);
                let rdoa = d.dot(&oa);
                let oaoa = oa.dot(&oa);
                let aa = baba - bard * bard;
                let bb = baba * rdoa - baoa * bard;
                let cc = baba * oaoa - baoa * baoa - radius * radius * baba;
                let h = bb * bb - aa * cc;
                let mut best: Option<f64> = None;
                if h >= 0.0 && aa.abs() > 1e-12 {
                    let t = (-bb - h.sqrt()) / aa;
                    let y = baoa + t * bard;
                    if y > 0.0 && y < baba && t >= 0.0 {
                        best = Some(t);
                    }
                }
                if best.is_none() {
                    for cap in [pa, pb] {
                        let oc = o - cap;
                        let b2 = d.dot(&oc);
                        let c2 = oc.dot(&oc) - radius * radius;
                        let h2 = b2 * b2 - c2;
                        if h2 >= 0.0 {
                            let t = -b2 - h2.sqrt();
                            if t >= 0.0 && best.is_none_or(|bt| t < bt) {
                                best = Some(t);
                            }
                        }
                    }
                }
                let t = best?;
                let hit = o + d * t;
                let h = ((hit - pa).dot(&ba) / baba).clamp(0.0, 1.0);
                Some((t, (hit - (pa + ba * h)).normalize()))
            }
        }
    }
}

/// Anatomical frame → tibia-in-flexion frame: rotation of `flexion_deg` about the x axis
/// through `centre` (the tibia swings posteriorly as the knee flexes).
pub fn flexion(centre: [f64; 3], flexion_deg: f64) -> Pose {
    let c = nalgebra::Translation3::new(centre[0], centre[1], centre[2]);
    let r = crate::geom::rotation_deg(Vector3::x(), flexion_deg);
    Pose::from_parts(c, nalgebra::UnitQuaternion::identity())
        * r
        * Pose::from_parts(c.inverse(), nalgebra::UnitQuaternion::identity())
}

impl Anatomy {
    /// A knee of typical adult size, mirrored for `side`, sitting at `ct_from_anat`.
    /// `scale` (≈0.9–1.1) varies the size between synthetic patients.
    pub fn standard(side: KneeSide, ct_from_anat: Pose, scale: f64) -> Self {
        let m = match side {
            KneeSide::Right => 1.0, // medial is the patient's left (+x)
            KneeSide::Left => -1.0,
        };
        let s = |x: f64, y: f64, z: f64| [m * x * scale, y * scale, z * scale];
        let r = |x: f64, y: f64, z: f64| [x * scale, y * scale, z * scale];
        let ell = |structure, centre, radii| Part {
            structure,
            shape: Shape::Ellipsoid { centre, radii },
            shaft: false,
        };
        let cap = |structure, a, b, radius: f64, shaft| Part {
            structure,
            shape: Shape::Capsule {
                a,
                b,
                radius: radius * scale,
            },
            shaft,
        };
        // The anatomical femoral shaft leans ~6° laterally from the mechanical axis.
        let lean = 6f64.to_radians();
        let shaft_top = s(-175.0 * lean.sin(), -4.0, 40.0 + 175.0 * lean.cos());
        let parts = vec![
            // Femur
            ell(Structure::Femur, s(21.0, 6.0, 22.0), r(15.0, 24.0, 19.5)), // medial condyle
            ell(Structure::Femur, s(-22.0, 6.0, 22.5), r(15.0, 24.0, 20.0)), // lateral condyle
            ell(Structure::Femur, s(0.0, 2.0, 45.0), r(34.0, 26.0, 28.0)),  // metaphysis
            ell(Structure::Femur, s(0.0, -12.0, 32.0), r(28.0, 14.0, 22.0)), // trochlea
            cap(Structure::Femur, s(0.0, 0.0, 55.0), shaft_top, 14.0, true),
            // Tibia
            ell(Structure::Tibia, s(0.0, 4.0, -14.0), r(38.0, 26.0, 11.5)), // plateau
            ell(Structure::Tibia, s(0.0, 3.0, -35.0), r(30.0, 22.0, 28.0)), // metaphysis
            ell(Structure::Tibia, s(0.0, -20.0, -38.0), r(10.0, 8.0, 12.0)), // tubercle
            cap(
                Structure::Tibia,
                s(0.0, 2.0, -50.0),
                s(0.0, 0.0, -240.0),
                13.0,
                true,
            ),
            // Patella and fibula
            ell(Structure::Patella, s(0.0, -38.0, 30.0), r(22.0, 9.0, 20.0)),
            ell(Structure::Fibula, s(-34.0, 22.0, -32.0), r(8.5, 8.5, 9.0)),
            cap(
                Structure::Fibula,
                s(-34.0, 22.0, -36.0),
                s(-37.0, 18.0, -240.0),
                6.5,
                true,
            ),
        ];
        Anatomy {
            side,
            ct_from_anat,
            parts,
            cortex_mm: 2.5 * scale,
            leg_radii_mm: [64.0 * scale, 56.0 * scale],
            fat_mm: 7.0 * scale,
            flexion_centre: s(0.0, 6.0, 22.0),
        }
    }

    /// Signed distance to `structure` (union of its parts) at an anatomical point.
    pub fn structure_sdf(&self, structure: Structure, p: &Vector3<f64>) -> f64 {
        self.parts
            .iter()
            .filter(|part| part.structure == structure)
            .map(|part| part.shape.sdf(p))
            .fold(f64::INFINITY, f64::min)
    }

    /// The tissue at an anatomical point and, when in bone, which structure.
    pub fn tissue_at(&self, p: &Vector3<f64>) -> (Tissue, Option<Structure>) {
        let mut best = (f64::INFINITY, None, false);
        for part in &self.parts {
            let d = part.shape.sdf(p);
            if d < best.0 {
                best = (d, Some(part.structure), part.shaft);
            }
        }
        let (d, structure, shaft) = best;
        if d <= 0.0 {
            let t = if d > -self.cortex_mm {
                Tissue::Cortical
            } else if shaft && p.z.abs() > 70.0 {
                Tissue::Marrow
            } else {
                Tissue::Cancellous
            };
            return (t, structure);
        }
        let leg = self.leg_sdf(p);
        if leg > 0.0 {
            return (Tissue::Air, None);
        }
        if d < 3.0 && self.in_joint(p) {
            return (Tissue::Cartilage, None);
        }
        if leg > -self.fat_mm {
            (Tissue::Fat, None)
        } else {
            (Tissue::Muscle, None)
        }
    }

    /// Between femur and tibia (or femur and patella): cartilage and joint fluid.
    fn in_joint(&self, p: &Vector3<f64>) -> bool {
        let f = self.structure_sdf(Structure::Femur, p);
        f < 3.0
            && (self.structure_sdf(Structure::Tibia, p) < 3.0
                || self.structure_sdf(Structure::Patella, p) < 2.5)
    }

    /// Signed distance to the soft-tissue envelope (approximate), mm.
    pub fn leg_sdf(&self, p: &Vector3<f64>) -> f64 {
        let [a, b] = self.leg_radii_mm;
        let q = nalgebra::Vector2::new(p.x / a, (p.y - 2.0) / b);
        (q.norm() - 1.0) * a.min(b)
    }

    /// Smoothly blended CT value (HU, noise-free) at an anatomical point: partial-volume
    /// ramps of `ramp_mm` at every interface so resampling and thresholds behave.
    pub fn hu_at(&self, p: &Vector3<f64>, ramp_mm: f64) -> f64 {
        let w = |d: f64| (0.5 - d / ramp_mm).clamp(0.0, 1.0);
        let leg = self.leg_sdf(p);
        let soft = lerp(hu(Tissue::Fat), hu(Tissue::Muscle), w(leg + self.fat_mm));
        let mut value = lerp(hu(Tissue::Air), soft, w(leg));
        let mut best = (f64::INFINITY, false);
        for part in &self.parts {
            let d = part.shape.sdf(p);
            if d < best.0 {
                best = (d, part.shaft);
            }
        }
        let (d, shaft) = best;
        if d < ramp_mm {
            let inner = if shaft && p.z.abs() > 70.0 {
                hu(Tissue::Marrow)
            } else {
                hu(Tissue::Cancellous)
            };
            let bone = lerp(inner, hu(Tissue::Cortical), w(-(d + self.cortex_mm)));
            value = lerp(value, bone, w(d));
        } else if d < 3.0 && leg < 0.0 && self.in_joint(p) {
            value = hu(Tissue::Cartilage);
        }
        value
    }

    /// Noise-free T1-weighted MR intensity (arbitrary units) at an anatomical point.
    pub fn mr_at(&self, p: &Vector3<f64>) -> f64 {
        t1(self.tissue_at(p).0)
    }

    /// The planned planes and landmarks in the CT frame. `distal_resection_mm` and
    /// `tibial_resection_mm` vary between patients; chamfers are at 45°, the tibial cut has
    /// `tibial_slope_deg` of posterior slope, the distal cut is perpendicular to the femoral
    /// mechanical axis.
    pub fn plan(
        &self,
        distal_resection_mm: f64,
        tibial_resection_mm: f64,
        tibial_slope_deg: f64,
    ) -> (Vec<PlannedPlane>, Vec<(String, Landmark)>) {
        let m = match self.side {
            KneeSide::Right => 1.0,
            KneeSide::Left => -1.0,
        };
        let sc = self.scale();
        let femur_distal_z = self.lowest_point_z(Structure::Femur);
        let tibia_top_z = self.highest_point_z(Structure::Tibia);
        let front_y = self.extreme_y(Structure::Femur, -1.0, 11.0 * sc); // anterior trochlea
        let back_y = self.extreme_y(Structure::Femur, 1.0, 22.0 * sc); // posterior condyles
        let zd = femur_distal_z + distal_resection_mm; // distal cut height
        let ya = front_y + 8.0 * sc; // anterior cut
        let yp = back_y - 9.0 * sc; // posterior cut
        let s2 = std::f64::consts::FRAC_1_SQRT_2;
        let slope = tibial_slope_deg.to_radians();
        let zt = tibia_top_z - tibial_resection_mm;
        let lateral = -m; // chamfers are swept from the lateral side (the robot's side)
        struct P {
            id: &'static str,
            bone: Bone,
            n: Vector3<f64>,
            point: Vector3<f64>,
            entry: Vector3<f64>,
            dir: Vector3<f64>,
            resection: f64,
            depth: f64,
        }
        let ant_chamfer_n = Vector3::new(0.0, -s2, -s2);
        let ant_corner = Vector3::new(0.0, ya, zd);
        let post_chamfer_n = Vector3::new(0.0, s2, -s2);
        let post_corner = Vector3::new(0.0, yp, zd);
        let planes = [
            P {
                id: "distal_femur",
                bone: Bone::Femur,
                n: -Vector3::z(),
                point: Vector3::new(0.0, 0.0, zd),
                entry: Vector3::new(0.0, ya - 2.0, zd),
                dir: Vector3::y(),
                resection: distal_resection_mm,
                depth: (yp - ya) + 12.0 * sc,
            },
            P {
                id: "anterior_condyle",
                bone: Bone::Femur,
                n: -Vector3::y(),
                point: Vector3::new(0.0, ya, 0.0),
                entry: Vector3::new(0.0, ya, zd - 2.0),
                dir: Vector3::z(),
                resection: ya - front_y,
                depth: 30.0 * sc,
            },
            P {
                id: "posterior_condyle",
                bone: Bone::Femur,
                n: Vector3::y(),
                point: Vector3::new(0.0, yp, 0.0),
                entry: Vector3::new(0.0, yp, zd - 2.0),
                dir: Vector3::z(),
                resection: back_y - yp,
                depth: 24.0 * sc,
            },
            P {
                id: "anterior_chamfer",
                bone: Bone::Femur,
                n: ant_chamfer_n,
                // through the line 8 mm in from the anterior–distal corner on both cuts
                point: ant_corner + Vector3::new(0.0, 8.0 * sc, 0.0),
                entry: ant_corner + Vector3::new(lateral * 42.0 * sc, 4.0 * sc, 4.0 * sc),
                dir: Vector3::new(-lateral, 0.0, 0.0),
                resection: 8.0 * sc * s2,
                depth: 84.0 * sc,
            },
            P {
                id: "posterior_chamfer",
                bone: Bone::Femur,
                n: post_chamfer_n,
                point: post_corner - Vector3::new(0.0, 7.0 * sc, 0.0),
                entry: post_corner + Vector3::new(lateral * 42.0 * sc, -3.5 * sc, 3.5 * sc),
                dir: Vector3::new(-lateral, 0.0, 0.0),
                resection: 7.0 * sc * s2,
                depth: 84.0 * sc,
            },
            P {
                id: "tibial",
                bone: Bone::Tibia,
                n: Vector3::new(0.0, slope.sin(), slope.cos()),
                point: Vector3::new(0.0, 4.0 * sc, zt),
                entry: Vector3::new(0.0, -24.0 * sc, 0.0),
                dir: Vector3::new(0.0, slope.cos(), -slope.sin()),
                resection: tibial_resection_mm,
                depth: 52.0 * sc,
            },
        ];
        let r = self.ct_from_anat.rotation;
        let out = planes
            .iter()
            .map(|p| {
                // Project the entry onto the plane so it lies on it exactly.
                let off = p.n.dot(&p.point);
                let entry = p.entry - p.n * (p.n.dot(&p.entry) - off);
                let n_ct = r * p.n;
                let entry_ct = self.ct_from_anat * Point3::from(entry);
                PlannedPlane {
                    id: p.id.to_string(),
                    bone: p.bone,
                    normal: n_ct.into(),
                    offset_mm: n_ct.dot(&entry_ct.coords),
                    resection_mm: p.resection,
                    cut_depth_mm: p.depth,
                    entry_mm: entry_ct.coords.into(),
                    cut_direction: (r * p.dir).into(),
                    window: None,
                }
            })
            .collect();
        let lm = |name: &str, bone, a: [f64; 3]| {
            let p = self.ct_from_anat * Point3::new(a[0], a[1], a[2]);
            (
                name.to_string(),
                Landmark {
                    bone,
                    position_mm: p.coords.into(),
                },
            )
        };
        let med = self.extreme_x(Structure::Femur, m, [21.0 * m * sc, 6.0 * sc, 22.0 * sc]);
        let lat = self.extreme_x(Structure::Femur, -m, [-22.0 * m * sc, 6.0 * sc, 22.5 * sc]);
        let landmarks = vec![
            lm("knee_centre", Bone::Femur, [0.0, 0.0, 0.0]),
            lm("femur_medial_epicondyle", Bone::Femur, med),
            lm("femur_lateral_epicondyle", Bone::Femur, lat),
            lm(
                "femur_medial_posterior_condyle",
                Bone::Femur,
                [21.0 * m * sc, 30.0 * sc, 22.0 * sc],
            ),
            lm(
                "femur_lateral_posterior_condyle",
                Bone::Femur,
                [-22.0 * m * sc, 30.0 * sc, 22.5 * sc],
            ),
            lm(
                "femur_distal_point",
                Bone::Femur,
                [21.0 * m * sc, 6.0 * sc, femur_distal_z],
            ),
            lm(
                "femur_mechanical_axis_proximal",
                Bone::Femur,
                [0.0, 0.0, 60.0 * sc],
            ),
            lm(
                "tibial_plateau_centre",
                Bone::Tibia,
                [0.0, 4.0 * sc, tibia_top_z],
            ),
            lm(
                "tibial_tubercle",
                Bone::Tibia,
                [0.0, -28.0 * sc, -38.0 * sc],
            ),
            lm(
                "tibia_mechanical_axis_distal",
                Bone::Tibia,
                [0.0, 0.0, -60.0 * sc],
            ),
        ];
        (out, landmarks)
    }

    fn scale(&self) -> f64 {
        // The tibial plateau's x semi-axis is 38 mm at scale 1.
        match self.parts[5].shape {
            Shape::Ellipsoid { radii, .. } => radii[0] / 38.0,
            Shape::Capsule { .. } => 1.0,
        }
    }

    fn lowest_point_z(&self, s: Structure) -> f64 {
        self.parts
            .iter()
            .filter(|p| p.structure == s)
            .map(|p| match p.shape {
                Shape::Ellipsoid { centre, radii } => centre[2] - radii[2],
                Shape::Capsule { a, b, radius } => a[2].min(b[2]) - radius,
            })
            .fold(f64::INFINITY, f64::min)
    }

    fn highest_point_z(&self, s: Structure) -> f64 {
        self.parts
            .iter()
            .filter(|p| p.structure == s)
            .map(|p| match p.shape {
                Shape::Ellipsoid { centre, radii } => centre[2] + radii[2],
                Shape::Capsule { a, b, radius } => a[2].max(b[2]) + radius,
            })
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Most anterior (`sign = −1`) or posterior (`+1`) bone surface at height `z`, x = 0 ± 25.
    fn extreme_y(&self, s: Structure, sign: f64, z: f64) -> f64 {
        let mut best = 0.0f64;
        for xi in -25..=25 {
            let x = xi as f64;
            let o = Vector3::new(x, sign * 200.0, z);
            let d = Vector3::new(0.0, -sign, 0.0);
            if let Some(t) = self.cast_structure(s, &o, &d) {
                let y = o.y + d.y * t;
                if sign * y > sign * best {
                    best = y;
                }
            }
        }
        best
    }

    /// Surface point of `s` hit by a ray along ±x through `through`.
    fn extreme_x(&self, s: Structure, sign: f64, through: [f64; 3]) -> [f64; 3] {
        let o = Vector3::new(sign * 200.0, through[1], through[2]);
        let d = Vector3::new(-sign, 0.0, 0.0);
        let t = self.cast_structure(s, &o, &d).unwrap_or(200.0);
        (o + d * t).into()
    }

    /// Nearest hit of a ray (anatomical frame) on one structure.
    pub fn cast_structure(&self, s: Structure, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        self.parts
            .iter()
            .filter(|p| p.structure == s)
            .filter_map(|p| p.shape.intersect(o, d).map(|h| h.0))
            .fold(None, |acc: Option<f64>, t| {
                Some(acc.map_or(t, |a| a.min(t)))
            })
    }
}

fn lerp(a: f64, b: f64, w: f64) -> f64 {
    a + (b - a) * w
}

/// Representative Hounsfield value of a tissue.
pub fn hu(t: Tissue) -> f64 {
    match t {
        Tissue::Air => -1000.0,
        Tissue::Fat => -100.0,
        Tissue::Muscle => 45.0,
        Tissue::Cartilage => 95.0,
        Tissue::Cortical => 1450.0,
        Tissue::Cancellous => 320.0,
        Tissue::Marrow => -40.0,
    }
}

/// Representative T1-weighted MR intensity of a tissue (fat bright, cortex dark).
pub fn t1(t: Tissue) -> f64 {
    match t {
        Tissue::Air => 4.0,
        Tissue::Fat => 920.0,
        Tissue::Muscle => 340.0,
        Tissue::Cartilage => 470.0,
        Tissue::Cortical => 25.0,
        Tissue::Cancellous => 640.0,
        Tissue::Marrow => 870.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn knee() -> Anatomy {
        Anatomy::standard(KneeSide::Right, Pose::identity(), 1.0)
    }

    #[test]
    fn tissues_are_where_the_shapes_say() {
        let a = knee();
        assert_eq!(
            a.tissue_at(&Vector3::new(0.0, 0.0, 200.0)).0,
            Tissue::Muscle
        );
        assert_eq!(
            a.tissue_at(&Vector3::new(21.0, 6.0, 22.0)),
            (Tissue::Cancellous, Some(Structure::Femur))
        );
        assert_eq!(
            a.tissue_at(&Vector3::new(0.0, 4.0, -14.0)).1,
            Some(Structure::Tibia)
        );
        assert_eq!(
            a.tissue_at(&Vector3::new(0.0, 0.0, 0.0)).1,
            None,
            "joint space is not bone"
        );
        assert_eq!(a.tissue_at(&Vector3::new(90.0, 0.0, 0.0)).0, Tissue::Air);
        assert_eq!(
            a.tissue_at(&Vector3::new(0.0, 58.0 - 3.0, 0.0)).0,
            Tissue::Fat
        );
        assert!(a.hu_at(&Vector3::new(21.0, 6.0, 22.0), 0.7) > 250.0);
    }

    #[test]
    fn ray_hits_agree_with_sdf() {
        let a = knee();
        for part in &a.parts {
            let o = Vector3::new(5.0, -300.0, 10.0);
            let target = match part.shape {
                Shape::Ellipsoid { centre, .. } => v(centre),
                Shape::Capsule { a, b, .. } => (v(a) + v(b)) / 2.0,
            };
            let d = (target - o).normalize();
            let (t, n) = part
                .shape
                .intersect(&o, &d)
                .expect("ray through the centre hits");
            let hit = o + d * t;
            assert!(part.shape.sdf(&hit).abs() < 1e-6, "{part:?}");
            assert!(n.dot(&d) < 0.0, "normal faces the ray");
        }
    }

    #[test]
    fn planes_cut_the_bones_they_belong_to() {
        let a = knee();
        let (planes, landmarks) = a.plan(9.0, 8.0, 3.0);
        assert_eq!(planes.len(), 6);
        for p in &planes {
            let n = v(p.normal);
            assert!((n.norm() - 1.0).abs() < 1e-12);
            let e = v(p.entry_mm);
            assert!(
                (n.dot(&e) - p.offset_mm).abs() < 1e-9,
                "{} entry on plane",
                p.id
            );
            assert!(
                n.dot(&v(p.cut_direction)).abs() < 1e-12,
                "{} travel in plane",
                p.id
            );
            // Along the cut, somewhere across the blade's width, the blade is in bone.
            let s = if p.bone == Bone::Femur {
                Structure::Femur
            } else {
                Structure::Tibia
            };
            let across = v(p.normal).cross(&v(p.cut_direction));
            let mut inside = 0;
            for k in 0..=20 {
                let c = e + v(p.cut_direction) * (p.cut_depth_mm * k as f64 / 20.0);
                let hit = (-25..=25).any(|w| a.structure_sdf(s, &(c + across * w as f64)) < 0.0);
                inside += hit as usize;
            }
            assert!(
                inside >= 10,
                "{}: only {inside}/21 stations along the cut are in bone",
                p.id
            );
        }
        // Distal cut: 9 mm above the most distal femoral point, perpendicular to z.
        let distal = &planes[0];
        assert_eq!(distal.normal, [0.0, 0.0, -1.0]);
        let low = landmarks
            .iter()
            .find(|l| l.0 == "femur_distal_point")
            .unwrap()
            .1
            .position_mm;
        assert!(((-distal.offset_mm) - low[2] - 9.0).abs() < 1e-9);
    }
}
