//! Safety masks: a state machine over the action sequence and, per step, the admissible set
//! of next actions (primitives, planes, bin ranges) that constrained decoding may sample from.
//!
//! Rules (limits in [`SafetyLimits`]):
//! - MOVE is always admissible, with every target coordinate inside the workspace box around
//!   the knee centre; it ends any alignment.
//! - ALIGN on plane `p` is admissible only during `p`'s resection phase and with the blade
//!   inside `p`'s approach zone (distance and angle to the plane) at its latest tracked state,
//!   at most [`SafetyLimits::approach_max_age_ns`] old (the robot holds still before an ALIGN;
//!   a short occlusion of a marker does not void the approach).
//! - CUT on `p` is admissible only when the last action was an ALIGN or CUT on `p` (no CUT
//!   before a valid ALIGN), with the blade tracked on `p` within the cut tolerance, and to a
//!   depth of at most the planned depth plus a margin.
//!
//! A CUT needs the blade tracked at its own step; with no recent tracked state neither ALIGN
//! nor CUT is admissible.

use serde::Serialize;

use crate::align::timeline::BladePlane;
use crate::ingest::case::Plan;

use super::agt::Action;
use super::registry::{Quantizer, quantizer};

/// Tolerances of the safety rules.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SafetyLimits {
    /// Largest |blade distance| to the plane at which an ALIGN may start, mm.
    pub approach_distance_mm: f64,
    /// Largest blade angle to the plane at which an ALIGN may start, degrees.
    pub approach_angle_deg: f64,
    /// Oldest tracked blade state an ALIGN may rely on, ns.
    pub approach_max_age_ns: i64,
    /// Largest |blade distance| to the plane at which a CUT may start, mm.
    pub cut_distance_mm: f64,
    /// Largest blade angle to the plane at which a CUT may start, degrees.
    pub cut_angle_deg: f64,
    /// How far a CUT may go beyond the planned depth, mm.
    pub depth_margin_mm: f64,
    /// Half-size of the MOVE/ALIGN workspace box around the knee centre, mm (default: the
    /// whole `position_mm` range; set it to the robot's reachable box at the site).
    pub workspace_half_mm: f64,
}

impl Default for SafetyLimits {
    fn default() -> Self {
        SafetyLimits {
            approach_distance_mm: 30.0,
            approach_angle_deg: 15.0,
            approach_max_age_ns: 1_000_000_000,
            cut_distance_mm: 1.0,
            cut_angle_deg: 2.0,
            depth_margin_mm: 2.0,
            workspace_half_mm: 128.0,
        }
    }
}

/// Where the action sequence stands: the grammar's start state for the next block.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize)]
#[serde(tag = "state", content = "plane", rename_all = "snake_case")]
pub enum SafetyState {
    /// No alignment is active.
    #[default]
    Free,
    /// The blade was aligned to this plane by the last ALIGN (or CUT on it).
    Aligned(&'static str),
}

impl SafetyState {
    /// The state after `action`.
    pub fn after(self, action: &Action) -> SafetyState {
        match action {
            Action::Move { .. } => SafetyState::Free,
            Action::Align { plane, .. } | Action::Cut { plane, .. } => SafetyState::Aligned(plane),
        }
    }

    /// The grammar start rule for a block that begins in this state (`root`,
    /// `root_aligned_<plane>`).
    pub fn grammar_root(&self) -> String {
        match self {
            SafetyState::Free => "root".into(),
            SafetyState::Aligned(p) => format!("root_aligned_{p}"),
        }
    }
}

/// An inclusive bin range.
pub type BinRange = [u32; 2];

/// The admissible next actions at one step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Admissible {
    /// State before the action.
    pub state: SafetyState,
    /// Primitives allowed, in `MOVE, ALIGN, CUT` order.
    pub primitives: Vec<&'static str>,
    /// Planes an ALIGN may name.
    pub align_planes: Vec<&'static str>,
    /// Planes a CUT may name.
    pub cut_planes: Vec<&'static str>,
    /// `position_mm` bins allowed per axis for MOVE and ALIGN targets.
    pub target_bins: [BinRange; 3],
    /// `depth_mm` bins allowed for a CUT (on the plane of `cut_planes`), when one is allowed.
    pub depth_bins: Option<BinRange>,
}

/// Why an action is not admissible.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, thiserror::Error)]
#[error("{0}")]
pub struct Violation(pub String);

fn q(name: &str) -> &'static Quantizer {
    quantizer(name).expect("registry field")
}

fn range_bins(qz: &Quantizer, lo: f64, hi: f64) -> BinRange {
    let lo = qz.quantize(lo.max(qz.min)).unwrap_or(0);
    let hi = qz.quantize(hi.min(qz.max)).unwrap_or(qz.bins - 1);
    [lo, hi]
}

/// The admissible set at a step in `state`, with `phase_plane` the resection phase under way,
/// `recent` the latest tracked blade state against that plane (within the approach age) and
/// `blade` the state at this step (`None` when untracked).
pub fn admissible(
    state: SafetyState,
    phase_plane: Option<&'static str>,
    recent: Option<&BladePlane>,
    blade: Option<&BladePlane>,
    plan: &Plan,
    limits: &SafetyLimits,
) -> Admissible {
    let w = limits.workspace_half_mm;
    let target = range_bins(q("position_mm"), -w, w);
    let mut a = Admissible {
        state,
        primitives: vec!["MOVE"],
        align_planes: Vec::new(),
        cut_planes: Vec::new(),
        target_bins: [target; 3],
        depth_bins: None,
    };
    let on_phase = |b: &&BladePlane| Some(b.plane) == phase_plane;
    if let Some(b) = recent.filter(on_phase)
        && b.distance_mm.abs() <= limits.approach_distance_mm
        && b.angle_deg <= limits.approach_angle_deg
    {
        a.align_planes.push(b.plane);
    }
    if let (SafetyState::Aligned(p), Some(b)) = (state, blade)
        && b.plane == p
        && b.distance_mm.abs() <= limits.cut_distance_mm
        && b.angle_deg <= limits.cut_angle_deg
        && let Some(planned) = plan.planes.iter().find(|x| x.id == p)
    {
        a.cut_planes.push(p);
        a.depth_bins = Some(range_bins(
            q("depth_mm"),
            0.0,
            planned.cut_depth_mm + limits.depth_margin_mm,
        ));
    }
    if !a.align_planes.is_empty() {
        a.primitives.push("ALIGN");
    }
    if !a.cut_planes.is_empty() {
        a.primitives.push("CUT");
    }
    a
}

fn within(r: &BinRange, b: u32) -> bool {
    r[0] <= b && b <= r[1]
}

impl Admissible {
    /// Whether `action` is admissible; the error says which rule it breaks.
    pub fn check(&self, action: &Action) -> Result<(), Violation> {
        let targets = |t: &[u32; 3]| {
            for (axis, (b, r)) in t.iter().zip(&self.target_bins).enumerate() {
                if !within(r, *b) {
                    return Err(Violation(format!(
                        "target bin {b} on axis {} is outside the workspace bins {}..={}",
                        ["x", "y", "z"][axis],
                        r[0],
                        r[1]
                    )));
                }
            }
            Ok(())
        };
        match action {
            Action::Move { target, .. } => targets(target),
            Action::Align { plane, target } => {
                if !self.align_planes.contains(plane) {
                    return Err(Violation(format!(
                        "ALIGN on {plane} is not admissible here (admissible: {:?}): the blade must be tracked within the approach zone of the phase's plane",
                        self.align_planes
                    )));
                }
                targets(target)
            }
            Action::Cut { plane, depth } => {
                if !self.cut_planes.contains(plane) {
                    let why = match self.state {
                        SafetyState::Aligned(p) if p == *plane => {
                            "the blade is not tracked on the plane within the cut tolerance"
                                .to_string()
                        }
                        SafetyState::Aligned(p) => format!("the blade is aligned to {p}"),
                        SafetyState::Free => "no ALIGN on it precedes".into(),
                    };
                    return Err(Violation(format!(
                        "CUT on {plane} is not admissible: {why}"
                    )));
                }
                match self.depth_bins {
                    Some(r) if within(&r, *depth) => Ok(()),
                    Some(r) => Err(Violation(format!(
                        "CUT depth bin {depth} exceeds the planned depth plus margin (bins {}..={})",
                        r[0], r[1]
                    ))),
                    None => Err(Violation("CUT depth has no admissible range".into())),
                }
            }
        }
    }
}

/// Checks an action sequence against the state machine alone (no tracking state): returns
/// the index of the first CUT that no ALIGN on its plane precedes.
pub fn check_order(
    start: SafetyState,
    actions: &[Action],
) -> Result<SafetyState, (usize, Violation)> {
    let mut s = start;
    for (i, a) in actions.iter().enumerate() {
        if let Action::Cut { plane, .. } = a
            && s != SafetyState::Aligned(plane)
        {
            return Err((
                i,
                Violation(format!(
                    "CUT on {plane} without a preceding ALIGN on it (state: {s:?})"
                )),
            ));
        }
        s = s.after(a);
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::case::{Bone, PlannedPlane};

    fn plan() -> Plan {
        Plan {
            format_version: 1,
            frame: "CT_LPS_mm".into(),
            planes: vec![PlannedPlane {
                id: "tibial".into(),
                bone: Bone::Tibia,
                normal: [0.0, 0.0, 1.0],
                offset_mm: 0.0,
                resection_mm: 9.0,
                cut_depth_mm: 40.0,
                entry_mm: [0.0; 3],
                cut_direction: [0.0, 1.0, 0.0],
                window: None,
            }],
            landmarks: Default::default(),
        }
    }

    fn blade(d: f64, a: f64) -> BladePlane {
        BladePlane {
            plane: "tibial",
            distance_mm: d,
            angle_deg: a,
        }
    }

    #[test]
    fn cut_needs_an_align_on_its_plane_and_the_blade_on_it() {
        let p = plan();
        let l = SafetyLimits::default();
        let cut = Action::Cut {
            plane: "tibial",
            depth: 400,
        };
        let on = blade(0.2, 0.5);
        let free = admissible(
            SafetyState::Free,
            Some("tibial"),
            Some(&on),
            Some(&on),
            &p,
            &l,
        );
        assert_eq!(free.primitives, vec!["MOVE", "ALIGN"]);
        assert!(free.check(&cut).unwrap_err().0.contains("no ALIGN"));
        let aligned = admissible(
            SafetyState::Aligned("tibial"),
            Some("tibial"),
            Some(&on),
            Some(&on),
            &p,
            &l,
        );
        assert_eq!(aligned.primitives, vec!["MOVE", "ALIGN", "CUT"]);
        aligned.check(&cut).unwrap();
        // 40 mm + 2 mm margin = bin 420 is the last admissible depth.
        assert_eq!(aligned.depth_bins, Some([0, 420]));
        let deep = Action::Cut {
            plane: "tibial",
            depth: 421,
        };
        assert!(
            aligned
                .check(&deep)
                .unwrap_err()
                .0
                .contains("planned depth")
        );
        let off = admissible(
            SafetyState::Aligned("tibial"),
            Some("tibial"),
            Some(&on),
            Some(&blade(3.0, 0.5)),
            &p,
            &l,
        );
        assert!(off.check(&cut).unwrap_err().0.contains("cut tolerance"));
        // A recent state allows the ALIGN, but a CUT needs the blade tracked now.
        let blind = admissible(
            SafetyState::Aligned("tibial"),
            Some("tibial"),
            Some(&on),
            None,
            &p,
            &l,
        );
        assert_eq!(blind.primitives, vec!["MOVE", "ALIGN"]);
        let lost = admissible(
            SafetyState::Aligned("tibial"),
            Some("tibial"),
            None,
            None,
            &p,
            &l,
        );
        assert_eq!(lost.primitives, vec!["MOVE"]);
    }

    #[test]
    fn align_needs_the_phase_plane_within_the_approach_zone() {
        let p = plan();
        let l = SafetyLimits::default();
        let align = Action::Align {
            plane: "tibial",
            target: [512; 3],
        };
        let near = blade(25.0, 3.0);
        admissible(SafetyState::Free, Some("tibial"), Some(&near), None, &p, &l)
            .check(&align)
            .unwrap();
        for (phase, b) in [
            (None, near),
            (Some("tibial"), blade(35.0, 3.0)),
            (Some("tibial"), blade(5.0, 40.0)),
        ] {
            assert!(
                admissible(SafetyState::Free, phase, Some(&b), Some(&b), &p, &l)
                    .check(&align)
                    .is_err()
            );
        }
        let far_move = Action::Move {
            bone: Bone::Femur,
            target: [0, 512, 512],
        };
        let site = SafetyLimits {
            workspace_half_mm: 100.0,
            ..l
        };
        let e = admissible(SafetyState::Free, None, None, None, &p, &site)
            .check(&far_move)
            .unwrap_err();
        assert!(e.0.contains("workspace"), "{e}");
    }

    #[test]
    fn the_order_check_names_the_first_unaligned_cut() {
        let align = Action::Align {
            plane: "tibial",
            target: [512; 3],
        };
        let cut = |p| Action::Cut {
            plane: p,
            depth: 10,
        };
        let mv = Action::Move {
            bone: Bone::Tibia,
            target: [512; 3],
        };
        assert_eq!(
            check_order(SafetyState::Free, &[align, cut("tibial"), cut("tibial")]),
            Ok(SafetyState::Aligned("tibial"))
        );
        assert_eq!(
            check_order(SafetyState::Free, &[align, mv, cut("tibial")])
                .unwrap_err()
                .0,
            2
        );
        assert_eq!(
            check_order(SafetyState::Free, &[align, cut("distal_femur")])
                .unwrap_err()
                .0,
            1
        );
        assert!(check_order(SafetyState::Aligned("tibial"), &[cut("tibial")]).is_ok());
        assert_eq!(
            SafetyState::Aligned("tibial").grammar_root(),
            "root_aligned_tibial"
        );
    }
}
