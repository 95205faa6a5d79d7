//! PIT — preoperative imaging tokens: one block per case. The text carries the landmarks, the
//! planned planes and the segmented bones' shape descriptors, binned through the registry;
//! the images (ROI tensor, projections, plane-aware key views) travel beside it.
//!
//! Layout (`docs/tokens.md` §PIT):
//!
//! ```text
//! <PIT>
//!   <LANDMARK><LM_name> POS×3                         per known landmark, registry order
//!   <PLANE><PLANE_p> U×3 POS DEPTH POS×3 U×3         normal, offset, depth, entry, cut direction
//!   <DESC><FEMUR|TIBIA> VOL POS×3 <AXES> U×6 <EXTENT> POS×6
//! </PIT>
//! ```
//!
//! Positions are CT LPS mm relative to the knee centre; a plane's offset is `n·(x − c)` for
//! points `x` on it; the axes are the first two principal axes (the third is their cross
//! product); extents are `[min, max]` along each of the three axes from the centroid.

use serde::Serialize;

use crate::error::Result;
use crate::ingest::case::{Bone, PLANE_IDS, Plan};
use crate::ingest::preop::Preop;

use super::registry::{LANDMARK_IDS, quantizer};
use super::segment::{BoneDescriptor, SegmentOptions, segment_bones};
use super::text::{KneeAnchor, OutOfRangeCounts, TokenWriter};
use super::views::{PitImages, PitOptions as PitImageOptions, pit_images};

/// How the PIT block is built.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PitOptions {
    /// Bone segmentation.
    pub segment: SegmentOptions,
    /// ROI tensor, projections and key views.
    pub images: PitImageOptions,
}

/// The PIT block of a case.
#[derive(Debug, Clone)]
pub struct PitBlock {
    /// The token text.
    pub text: String,
    /// Tokens in `text`.
    pub tokens: usize,
    /// Values written `<OOR>`.
    pub out_of_range: OutOfRangeCounts,
    /// Plan landmarks not in the registry (not tokenized).
    pub unknown_landmarks: Vec<String>,
    /// Femur descriptor.
    pub femur: BoneDescriptor,
    /// Tibia descriptor.
    pub tibia: BoneDescriptor,
    /// The images.
    pub images: PitImages,
}

/// Writes the text part of the PIT block: landmarks, planes and bone descriptors.
pub fn pit_text(
    plan: &Plan,
    anchor: &KneeAnchor,
    bones: &[(Bone, &BoneDescriptor)],
) -> (TokenWriter, Vec<String>) {
    let f = |n| quantizer(n).expect("registry field");
    let (pos, unit, depth, vol) = (
        f("position_mm"),
        f("unit_component"),
        f("depth_mm"),
        f("volume_ml"),
    );
    let mut w = TokenWriter::with_capacity(400);
    w.keyword("<PIT>");
    for id in LANDMARK_IDS {
        if let Some(l) = plan.landmarks.get(id) {
            w.keyword("<LANDMARK>");
            w.keyword(&format!("<LM_{id}>"));
            w.values(pos, &anchor.relative(l.position_mm));
        }
    }
    let unknown = plan
        .landmarks
        .keys()
        .filter(|k| !LANDMARK_IDS.contains(&k.as_str()))
        .cloned()
        .collect();
    for id in PLANE_IDS {
        let Some(p) = plan.planes.iter().find(|p| p.id == id) else {
            continue;
        };
        w.keyword("<PLANE>");
        w.keyword(&format!("<PLANE_{id}>"));
        w.values(unit, &p.normal);
        let c = anchor.knee_centre_mm;
        let n_dot_c: f64 = p.normal.iter().zip(c).map(|(n, c)| n * c).sum();
        w.value(pos, p.offset_mm - n_dot_c);
        w.value(depth, p.cut_depth_mm);
        w.values(pos, &anchor.relative(p.entry_mm));
        w.values(unit, &p.cut_direction);
    }
    for (bone, d) in bones {
        w.keyword("<DESC>");
        w.keyword(match bone {
            Bone::Femur => "<FEMUR>",
            Bone::Tibia => "<TIBIA>",
        });
        w.value(vol, d.volume_ml);
        w.values(pos, &d.centroid_mm);
        w.keyword("<AXES>");
        w.values(unit, &d.principal_axes[0]);
        w.values(unit, &d.principal_axes[1]);
        w.keyword("<EXTENT>");
        for e in &d.extents_mm {
            w.values(pos, e);
        }
    }
    w.keyword("</PIT>");
    (w, unknown)
}

/// Segments the CT, renders the images and writes the PIT block.
pub fn pit_block(preop: &Preop, anchor: &KneeAnchor, options: &PitOptions) -> Result<PitBlock> {
    let (seg, images) = rayon::join(
        || segment_bones(&preop.ct, &preop.plan, &options.segment),
        || pit_images(preop, &options.images),
    );
    let (seg, images) = (seg?, images?);
    let (w, unknown_landmarks) = pit_text(
        &preop.plan,
        anchor,
        &[(Bone::Femur, &seg.femur), (Bone::Tibia, &seg.tibia)],
    );
    Ok(PitBlock {
        text: w.text,
        tokens: w.tokens,
        out_of_range: w.out_of_range,
        unknown_landmarks,
        femur: seg.femur,
        tibia: seg.tibia,
        images,
    })
}
