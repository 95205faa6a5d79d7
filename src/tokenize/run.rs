//! The tokenize stage end to end: the aligned case → the PIT block, one TAST block per grid
//! step, and one AGT row per issued action with its safety mask.

use serde::Serialize;

use crate::align::run::Aligned;
use crate::align::timeline::{BladePlane, Timeline, blade_against_plane};
use crate::error::Result;
use crate::ingest::case_streams::{Case, Streams};
use crate::ingest::console::{ConsoleEvent, TargetFrame};
use crate::ingest::preop::Preop;

use super::agt::Action;
use super::pit::{PitBlock, PitOptions, pit_block};
use super::registry::OutOfRange;
use super::safety::{Admissible, SafetyLimits, SafetyState, admissible};
use super::tast::{
    DepthSummary, TastBlocks, TastFrames, TastOptions, depth_summaries, tast_blocks,
};
use super::text::{KneeAnchor, OutOfRangeCounts};

/// How a case is tokenized.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TokenizeOptions {
    /// PIT imaging options.
    pub pit: PitOptions,
    /// TAST options.
    pub tast: TastOptions,
    /// Safety-mask tolerances.
    pub safety: SafetyLimits,
    /// Oldest bone pose that puts a robot-base command target into the bone's CT frame,
    /// ns before the command's step (default 100 ms).
    pub max_command_pose_age_ns: i64,
}

impl Default for TokenizeOptions {
    fn default() -> Self {
        TokenizeOptions {
            pit: Default::default(),
            tast: Default::default(),
            safety: Default::default(),
            max_command_pose_age_ns: 100_000_000,
        }
    }
}

/// One issued motion command as an AGT target.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ActionRow {
    /// Grid step the command is placed on.
    pub step: usize,
    /// Console time of the command, reference clock ns.
    pub t_ns: i64,
    /// Console log line.
    pub console_line: u64,
    /// The command's verb (`MOVE`, `ALIGN`, `CUT`), also when it could not be binned.
    pub primitive: &'static str,
    /// The binned action (`None` when a parameter is outside the registry).
    pub action: Option<Action>,
    /// The action's token text (empty when `action` is `None`).
    pub text: String,
    /// The value that did not fit, if any.
    pub out_of_range: Option<OutOfRange>,
    /// Why a robot-base target could not be put into the bone's CT frame (no action).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unconverted: Option<String>,
    /// Largest |dequantized − commanded| over the action's parameters, mm.
    pub quantization_error_mm: f64,
    /// Safety state before the action.
    pub state: SafetyState,
    /// What the safety mask admits at this step.
    pub admissible: Admissible,
    /// The rule the action breaks, if any (a flagged ground truth, reported in QA).
    pub violation: Option<String>,
}

/// Counts the QA stage reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TokenQa {
    /// Values written `<OOR>` in PIT and TAST, and actions that did not fit.
    pub out_of_range: OutOfRangeCounts,
    /// TAST groups written `<NA>`, by group.
    pub missing: std::collections::BTreeMap<&'static str, u64>,
    /// Steps whose blade was beyond the plane-relative ranges (`<FAR>`, not an error).
    pub blade_far_steps: u64,
    /// Motion commands outside the grid (not placed).
    pub commands_outside_grid: usize,
    /// Commands with a robot-base target that could not be put into the bone's CT frame
    /// (the bone untracked around the command): no action, named in the action row.
    #[serde(skip_serializing_if = "is_zero")]
    pub commands_unconverted: usize,
    /// Actions the safety mask does not admit.
    pub safety_violations: usize,
    /// Tokens of the PIT block.
    pub pit_tokens: usize,
    /// Mean tokens of a TAST block.
    pub tast_tokens_mean: f64,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// A tokenized case.
#[derive(Debug, Clone)]
pub struct CaseTokens {
    /// The anchor of every position.
    pub anchor: KneeAnchor,
    /// The preoperative block with its images.
    pub pit: PitBlock,
    /// One TAST block per grid step.
    pub tast: TastBlocks,
    /// The issued actions.
    pub actions: Vec<ActionRow>,
    /// RGB-D depth summaries per frame of the index.
    pub depth: Vec<DepthSummary>,
    /// QA counts.
    pub qa: TokenQa,
}

/// The blade against the phase's plane at `step` from the latest tracked end-effector and
/// bone poses no older than `max_age_ns` (the bone and the robot hold still before an ALIGN,
/// so a short marker occlusion does not void the approach).
fn recent_blade(
    timeline: &Timeline,
    frames: &TastFrames,
    plan: &crate::ingest::case::Plan,
    step: usize,
    max_age_ns: i64,
) -> Option<BladePlane> {
    let id = timeline.phase_plane[step]?;
    let plane = plan.planes.iter().find(|p| p.id == id)?;
    let at = timeline.grid.t(step);
    let latest = |col: &crate::align::timeline::PoseColumn| {
        (0..=step)
            .rev()
            .take_while(|&k| at - timeline.grid.t(k) <= max_age_ns)
            .find(|&k| col.valid[k])
    };
    let bone_col = match plane.bone {
        crate::ingest::case::Bone::Femur => &timeline.femur,
        crate::ingest::case::Bone::Tibia => &timeline.tibia,
    };
    let p = frames.ct_from_blade_at(
        timeline,
        plane.bone,
        latest(bone_col)?,
        latest(&timeline.end_effector)?,
    )?;
    let (distance_mm, angle_deg) = blade_against_plane(&p, plane);
    Some(BladePlane {
        plane: id,
        distance_mm,
        angle_deg,
    })
}

/// A command's robot-base target in its bone's CT frame at grid step `step`:
/// `ct_from_tracker(bone, k) · tracker_from_base · target`, with the bone's pose at the
/// latest tracked step at most `max_age_ns` before (or at) the command's step.
fn base_target_in_ct(
    cmd: &crate::ingest::console::Command,
    timeline: &Timeline,
    frames: &TastFrames,
    tracker_from_base: Option<&crate::geom::Pose>,
    step: usize,
    max_age_ns: i64,
) -> std::result::Result<crate::ingest::console::Command, String> {
    let tracker_from_base =
        tracker_from_base.ok_or("there is no robot_base_from_tracker to put it into the CT")?;
    let at = timeline.grid.t(step);
    let col = match cmd.bone() {
        crate::ingest::case::Bone::Femur => &timeline.femur,
        crate::ingest::case::Bone::Tibia => &timeline.tibia,
    };
    let k = (0..=step)
        .rev()
        .take_while(|&k| at - timeline.grid.t(k) <= max_age_ns)
        .find(|&k| col.valid[k])
        .ok_or_else(|| {
            format!(
                "the {} marker ({}) is not tracked within {:.0} ms before the command's step {step}, so the target cannot be put into its CT frame",
                match cmd.bone() {
                    crate::ingest::case::Bone::Femur => "femur",
                    crate::ingest::case::Bone::Tibia => "tibia",
                },
                col.name,
                max_age_ns as f64 * 1e-6
            )
        })?;
    let ct_from_tracker = frames
        .ct_from_tracker(timeline, cmd.bone(), k)
        .ok_or("the bone pose is not valid")?;
    let p = ct_from_tracker * tracker_from_base * nalgebra::Point3::from(cmd.target_mm());
    Ok(cmd.in_ct([p.x, p.y, p.z]))
}

/// Tokenizes an aligned case.
pub fn tokenize_case(
    case: &Case,
    streams: &Streams,
    preop: &Preop,
    aligned: &Aligned,
    options: &TokenizeOptions,
) -> Result<CaseTokens> {
    let (pit, depth) = rayon::join(
        || case_pit(case, preop, &options.pit),
        || case_depth(streams),
    );
    tokenize_case_with(case, streams, preop, aligned, options, pit?, depth?)
}

/// The PIT block of a case: needs only the preoperative inputs, so a build computes it
/// while the intraoperative streams are still being read and aligned.
pub fn case_pit(case: &Case, preop: &Preop, options: &PitOptions) -> Result<PitBlock> {
    let anchor = KneeAnchor::from_plan(&preop.plan, &case.path(&case.manifest.files.plan))?;
    pit_block(preop, &anchor, options)
}

/// Depth summaries of every RGB-D frame (empty without RGB-D): needs only the frame index,
/// so a build decodes the frames while the streams are aligned.
pub fn case_depth(streams: &Streams) -> Result<Vec<DepthSummary>> {
    match &streams.rgbd {
        Some((index, report)) => depth_summaries(index, report.calibration.depth_scale),
        None => Ok(Vec::new()),
    }
}

/// [`tokenize_case`] with the PIT block ([`case_pit`]) and depth summaries ([`case_depth`])
/// already computed.
pub fn tokenize_case_with(
    case: &Case,
    streams: &Streams,
    preop: &Preop,
    aligned: &Aligned,
    options: &TokenizeOptions,
    pit: PitBlock,
    depth: Vec<DepthSummary>,
) -> Result<CaseTokens> {
    let timeline = &aligned.timeline;
    let plan = &preop.plan;
    let anchor = KneeAnchor::from_plan(plan, &case.path(&case.manifest.files.plan))?;
    let frames = TastFrames::new(
        &preop.registration,
        &case.path(&case.manifest.files.registration),
        anchor,
    )?;

    let mut qa = TokenQa::default();
    let events = &streams.console.events;
    // Robot-base targets go through the tracker: the given hand–eye calibration, else the
    // one the motion-based calibration estimated.
    // The tolerance of the align stage (registration.json was checked before).
    let tracker_from_base = match &preop.registration.robot_base_from_tracker {
        Some(t) => t.matrix.to_pose(1e-3).ok(),
        None => aligned
            .provenance
            .motion
            .robot_base_from_tracker
            .to_pose(1e-3)
            .ok(),
    }
    .map(|p| p.inverse());
    let placed: usize = timeline.command.iter().flatten().count();
    qa.commands_outside_grid = streams.console.commands().count() - placed;
    let mut actions = Vec::new();
    let mut state = SafetyState::Free;
    for (step, idx) in timeline
        .command
        .iter()
        .enumerate()
        .filter_map(|(k, c)| c.map(|i| (k, i)))
    {
        let e = &events[idx as usize];
        let ConsoleEvent::Command(logged) = &e.event else {
            continue;
        };
        let converted;
        let cmd = match logged.frame() {
            TargetFrame::Ct => logged,
            TargetFrame::Base => match base_target_in_ct(
                logged,
                timeline,
                &frames,
                tracker_from_base.as_ref(),
                step,
                options.max_command_pose_age_ns,
            ) {
                Ok(c) => {
                    converted = c;
                    &converted
                }
                Err(why) => {
                    // No action: the row says why (console line, the untracked bone).
                    qa.commands_unconverted += 1;
                    actions.push(ActionRow {
                        step,
                        t_ns: e.t_ns,
                        console_line: e.line,
                        primitive: logged.verb(),
                        action: None,
                        text: String::new(),
                        out_of_range: None,
                        unconverted: Some(format!(
                            "line {}: a target in the robot base frame: {why}",
                            e.line
                        )),
                        quantization_error_mm: f64::NAN,
                        state,
                        admissible: admissible(
                            state,
                            timeline.phase_plane[step],
                            None,
                            timeline.blade_plane[step].as_ref(),
                            plan,
                            &options.safety,
                        ),
                        violation: None,
                    });
                    continue;
                }
            },
        };
        let adm = admissible(
            state,
            timeline.phase_plane[step],
            recent_blade(
                timeline,
                &frames,
                plan,
                step,
                options.safety.approach_max_age_ns,
            )
            .as_ref(),
            timeline.blade_plane[step].as_ref(),
            plan,
            &options.safety,
        );
        let (action, text, oor, err) = match Action::from_command(cmd, &anchor) {
            Ok(a) => {
                let d = a.decode(Some(&anchor));
                let mut err: f64 = 0.0;
                if let Some(t) = d.target_ct_mm {
                    for (x, y) in t.iter().zip(cmd.target_mm()) {
                        err = err.max((x - y).abs());
                    }
                }
                if let (Some(dd), crate::ingest::console::Command::Cut { depth_mm, .. }) =
                    (d.depth_mm, cmd)
                {
                    err = err.max((dd - depth_mm).abs());
                }
                (Some(a), a.text(), None, err)
            }
            Err(e) => {
                qa.out_of_range.record(&e);
                (None, String::new(), Some(e), f64::NAN)
            }
        };
        let violation = action.and_then(|a| adm.check(&a).err()).map(|v| v.0);
        qa.safety_violations += violation.is_some() as usize;
        let before = state;
        if let Some(a) = &action {
            state = state.after(a);
        }
        actions.push(ActionRow {
            step,
            t_ns: e.t_ns,
            console_line: e.line,
            primitive: cmd.verb(),
            action,
            text,
            out_of_range: oor,
            unconverted: None,
            quantization_error_mm: err,
            state: before,
            admissible: adm,
            violation,
        });
    }
    let issued: Vec<(usize, Action)> = actions
        .iter()
        .filter_map(|r| r.action.map(|a| (r.step, a)))
        .collect();
    let rgbd_t_ns: Vec<i64> = streams
        .rgbd
        .as_ref()
        .map(|(index, _)| {
            index
                .frames
                .iter()
                .map(|f| timeline.clocks.camera.to_reference(f.t_dev_ns))
                .collect()
        })
        .unwrap_or_default();
    let tast = tast_blocks(
        timeline,
        &frames,
        plan,
        &issued,
        &rgbd_t_ns,
        &depth,
        options
            .tast
            .max_rgbd_age_ns
            .unwrap_or(case.manifest.clock.camera_period_ns().unwrap_or(0) * 3 / 2),
    );
    qa.blade_far_steps = tast.blade_far;
    qa.out_of_range.merge(&pit.out_of_range);
    qa.out_of_range.merge(&tast.out_of_range);
    qa.missing = tast.missing.clone();
    qa.pit_tokens = pit.tokens;
    qa.tast_tokens_mean = if tast.tokens.is_empty() {
        0.0
    } else {
        tast.tokens.iter().map(|&n| f64::from(n)).sum::<f64>() / tast.tokens.len() as f64
    };
    Ok(CaseTokens {
        anchor,
        pit,
        tast,
        actions,
        depth,
        qa,
    })
}

/// Writes a tokenized case into `out` (replaced as a whole: built in a sibling temporary
/// folder, then renamed): `pit.txt`, `tast.tsv` (step, t_ns, tokens, rgbd_frame, text), `agt.jsonl` (one
/// action row per line), `qa.json`, `views.json` with the geometry of `views/*.png`, and the
/// ROI tensor as `roi_ct.nii.gz` (+ `roi_mr.nii.gz`). Returns the number of files written.
pub fn write_token_dir(
    tokens: &CaseTokens,
    timeline: &Timeline,
    out: &std::path::Path,
) -> Result<usize> {
    use crate::error::{Error, IoContext};
    use std::fmt::Write as _;
    let name = out
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| Error::Config(format!("{}: not a folder name", out.display())))?;
    let tmp = out.with_file_name(format!(".{name}.partial-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).at(&tmp)?;
    }
    std::fs::create_dir_all(tmp.join("views")).at(&tmp)?;
    let mut files = 0;
    let mut put = |rel: &str, bytes: &[u8]| -> Result<()> {
        let p = tmp.join(rel);
        files += 1;
        std::fs::write(&p, bytes).at(&p)
    };
    put("pit.txt", format!("{}\n", tokens.pit.text).as_bytes())?;
    let mut tsv = String::from("step\tt_ns\ttokens\trgbd_frame\ttext\n");
    let t = &tokens.tast;
    for (k, (text, n)) in t.text.iter().zip(&t.tokens).enumerate() {
        let frame = t.rgbd_frame[k].map_or(String::new(), |f| f.to_string());
        let _ = writeln!(tsv, "{k}\t{}\t{n}\t{frame}\t{text}", timeline.grid.t(k));
    }
    put("tast.tsv", tsv.as_bytes())?;
    let mut agt = String::new();
    for row in &tokens.actions {
        agt += &serde_json::to_string(row).map_err(|e| Error::Config(format!("JSON: {e}")))?;
        agt.push('\n');
    }
    put("agt.jsonl", agt.as_bytes())?;
    put("qa.json", pretty(&tokens.qa)?.as_bytes())?;
    let images = &tokens.pit.images;
    let mut views = Vec::new();
    for m in &images.mips {
        let rel = format!("views/mip_{}.png", m.view);
        put(&rel, &m.png)?;
        views.push(serde_json::json!({
            "file": rel, "kind": "mip", "view": m.view, "width": m.width, "height": m.height,
            "spacing_mm": m.spacing_mm, "projection_lps": m.projection_lps,
            "right_lps": m.right_lps, "up_lps": m.up_lps,
        }));
    }
    for v in &images.key_views {
        let rel = format!("views/{}_{:+.1}mm.png", v.plane, v.offset_mm);
        put(&rel, &v.png)?;
        views.push(serde_json::json!({
            "file": rel, "kind": "key_view", "plane": v.plane, "offset_mm": v.offset_mm,
            "geometry": v.geometry,
        }));
    }
    put("views.json", pretty(&views)?.as_bytes())?;
    let roi = &images.roi;
    let geometry = crate::geom::VolumeGeometry {
        dims: roi.dims,
        lps_from_index: nalgebra::Matrix4::from_fn(|r, c| roi.lps_from_index[r][c]),
    };
    for (rel, data) in std::iter::once(("roi_ct.nii.gz", &roi.ct))
        .chain(roi.mr.iter().map(|m| ("roi_mr.nii.gz", m)))
    {
        crate::export::nifti_write::write_nifti(
            &tmp.join(rel),
            &geometry,
            crate::export::nifti_write::NiftiData::F32(data),
            "arthrocut PIT ROI",
        )?;
        files += 1;
    }
    if out.exists() {
        std::fs::remove_dir_all(out).at(out)?;
    }
    std::fs::rename(&tmp, out).at(out)?;
    Ok(files)
}

fn pretty<T: Serialize>(v: &T) -> Result<String> {
    serde_json::to_string_pretty(v)
        .map(|s| s + "\n")
        .map_err(|e| crate::error::Error::Config(format!("JSON: {e}")))
}
