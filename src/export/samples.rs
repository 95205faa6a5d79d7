//! Ready-to-train SFT samples: each issued action opens a sample whose prompt interleaves the
//! PIT block, the observation window `X_t` (W TAST blocks `stride` steps apart, ending Δt
//! before the action) and the previous action block, and whose target is the next H actions
//! `y_{t:t+H}` as one `<AGT>` block — the only supervised span. Packs concatenate samples of
//! one case up to a token budget with `<SEP>` between windows. `docs/shards.md` §samples.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::build::PreparedCase;
use super::curation::Flag;
use crate::error::{Error, IoContext, Result};
use crate::tokenize::agt::Action;
use crate::tokenize::tast::TastFrames;

/// The default instruction template (`schemas/sft-template.toml`).
pub const DEFAULT_TEMPLATE: &str = include_str!("../../schemas/sft-template.toml");

/// How samples are cut from a case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SampleOptions {
    /// TAST blocks in the observation window (W).
    pub window_blocks: usize,
    /// Grid steps between consecutive blocks of the window.
    pub stride_steps: usize,
    /// Actions in the target (H); fewer at the end of a case.
    pub horizon: usize,
    /// Δt: the window ends on the last grid step before the action's time minus this
    /// (latency compensation), ns ≥ 0.
    pub shift_ns: i64,
    /// RGB-D frames a sample carries at most (the most recent of the window).
    pub max_frames: usize,
    /// Whether a sample carries the 0 mm key view of its active plane.
    pub key_view: bool,
    /// Token budget of a pack.
    pub context_tokens: usize,
}

impl Default for SampleOptions {
    fn default() -> Self {
        SampleOptions {
            window_blocks: 8,
            stride_steps: 4,
            horizon: 3,
            shift_ns: 0,
            max_frames: 2,
            key_view: true,
            context_tokens: 8192,
        }
    }
}

impl SampleOptions {
    /// Positive window, stride and horizon; Δt ≥ 0; a budget of at least 256 tokens.
    pub fn check(&self) -> std::result::Result<(), String> {
        if self.window_blocks == 0 || self.stride_steps == 0 || self.horizon == 0 {
            return Err("window_blocks, stride_steps and horizon must be ≥ 1".into());
        }
        if self.shift_ns < 0 {
            return Err(format!("shift_ns = {} must be ≥ 0", self.shift_ns));
        }
        if self.context_tokens < 256 {
            return Err(format!(
                "context_tokens = {} is below 256",
                self.context_tokens
            ));
        }
        Ok(())
    }
}

/// The instruction template: a TOML file users edit (`schemas/sft-template.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Template {
    /// Template version.
    pub version: u32,
    /// System prompt of the trainer exports.
    pub system: String,
    /// The user turn with `{images} {pit} {intent} {window} {previous}`.
    pub user: String,
    /// The image placeholder trainers expect (`<image>`).
    pub image: String,
    /// Task intent per plane id, and `none` outside a resection phase.
    pub intent: BTreeMap<String, String>,
}

const PLACEHOLDERS: [&str; 5] = ["{images}", "{pit}", "{intent}", "{window}", "{previous}"];

impl Template {
    /// Parses and checks a template (`path` names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Template> {
        let t: Template = toml::from_str(text).map_err(|e| Error::invalid(path, e.to_string()))?;
        t.check().map_err(|m| Error::invalid(path, m))?;
        Ok(t)
    }

    /// The built-in template.
    pub fn default_template() -> Template {
        Template::parse(DEFAULT_TEMPLATE, Path::new("schemas/sft-template.toml"))
            .expect("the built-in template is valid")
    }

    /// Every placeholder once, no unknown `{…}`, an intent for every plane and `none`, and an
    /// image tag that is not itself a placeholder.
    pub fn check(&self) -> std::result::Result<(), String> {
        for p in PLACEHOLDERS {
            let n = self.user.matches(p).count();
            if n != 1 {
                return Err(format!("user must hold {p} exactly once (found {n})"));
            }
        }
        let mut rest = self.user.clone();
        for p in PLACEHOLDERS {
            rest = rest.replace(p, "");
        }
        if let Some(i) = rest.find('{') {
            let end = rest[i..].find('}').map_or(rest.len(), |j| i + j + 1);
            return Err(format!(
                "user holds an unknown placeholder {:?} (known: {})",
                &rest[i..end],
                PLACEHOLDERS.join(" ")
            ));
        }
        if self.image.is_empty() || self.image.contains('{') {
            return Err(format!("image = {:?} is not a usable tag", self.image));
        }
        for id in crate::ingest::case::PLANE_IDS.iter().chain(&["none"]) {
            if !self.intent.contains_key(*id) {
                return Err(format!("intent.{id} is missing"));
            }
        }
        Ok(())
    }

    /// BLAKE3 of the template's canonical JSON, for the manifest.
    pub fn hash(&self) -> String {
        blake3::hash(serde_json::to_string(self).unwrap_or_default().as_bytes())
            .to_hex()
            .to_string()
    }

    fn render(&self, images: usize, pit: &str, intent: &str, window: &str, prev: &str) -> String {
        let mut out = String::with_capacity(pit.len() + window.len() + 512);
        let mut rest = self.user.as_str();
        while let Some(i) = rest.find('{') {
            out.push_str(&rest[..i]);
            let tail = &rest[i..];
            let p = PLACEHOLDERS
                .iter()
                .find(|p| tail.starts_with(**p))
                .expect("checked template");
            match *p {
                "{images}" => (0..images).for_each(|_| out.push_str(&self.image)),
                "{pit}" => out.push_str(pit),
                "{intent}" => out.push_str(intent),
                "{window}" => out.push_str(window),
                _ => out.push_str(prev),
            }
            rest = &tail[p.len()..];
        }
        out.push_str(rest);
        out
    }
}

/// Counts the tokens a trainer's tokenizer will see, by a documented estimate: one token
/// per registry token (`<…>` or `</…>` of letters, digits and `_`, the registry's added tokens), one
/// per 4 bytes (rounded up) of other text, and for each image the Qwen2.5-VL count: the
/// image resized to multiples of 28 px (`smart_resize`, 3,136–12,845,056 px), one token per
/// 28×28 patch, plus the two vision delimiters.
#[derive(Debug, Clone, Copy, Default)]
pub struct TokenEstimate;

impl TokenEstimate {
    /// Tokens of text without image tags.
    pub fn text(&self, text: &str) -> usize {
        let b = text.as_bytes();
        let (mut n, mut run, mut i) = (0, 0usize, 0);
        while i < b.len() {
            if b[i] == b'<'
                && let Some(len) = b[i + 1..].iter().position(|&c| c == b'>')
                && len > 0
                && b[i + 1..i + 1 + len]
                    .iter()
                    .enumerate()
                    .all(|(j, c)| c.is_ascii_alphanumeric() || *c == b'_' || (j == 0 && *c == b'/'))
            {
                n += run.div_ceil(4) + 1;
                run = 0;
                i += len + 2;
                continue;
            }
            run += 1;
            i += 1;
        }
        n + run.div_ceil(4)
    }

    /// Tokens of one image of `width`×`height` px.
    pub fn image(&self, width: u32, height: u32) -> usize {
        let (h, w) = smart_resize(height as f64, width as f64);
        (h / 28) * (w / 28) + 2
    }
}

/// How the tokens of samples and packs are counted: by [`TokenEstimate`], or with a real
/// Hugging Face `tokenizer.json` (text; images are still counted as Qwen2.5-VL patches, the
/// vision tokens are not in the text tokenizer).
#[derive(Debug, Clone, Default)]
pub enum TokenCounter {
    /// [`TokenEstimate`].
    #[default]
    Estimate,
    /// A loaded `tokenizer.json` and the BLAKE3 of its bytes.
    Tokenizer(std::sync::Arc<tokenizers::Tokenizer>, String),
}

impl TokenCounter {
    /// Loads a `tokenizer.json`.
    pub fn from_file(path: &Path) -> Result<TokenCounter> {
        let bytes = std::fs::read(path).at(path)?;
        let t = tokenizers::Tokenizer::from_bytes(&bytes)
            .map_err(|e| Error::invalid(path, format!("not a Hugging Face tokenizer.json: {e}")))?;
        Ok(TokenCounter::Tokenizer(
            std::sync::Arc::new(t),
            blake3::hash(&bytes).to_hex()[..16].to_string(),
        ))
    }

    /// `estimate`, or `tokenizer.json blake3:<hash>`: recorded in the shards' metadata.
    pub fn label(&self) -> String {
        match self {
            TokenCounter::Estimate => "estimate".into(),
            TokenCounter::Tokenizer(_, h) => format!("tokenizer.json blake3:{h}"),
        }
    }

    /// Tokens of `text` (without image tags).
    pub fn text(&self, text: &str) -> Result<usize> {
        match self {
            TokenCounter::Estimate => Ok(TokenEstimate.text(text)),
            TokenCounter::Tokenizer(t, _) => t
                .encode_fast(text, false)
                .map(|e| e.len())
                .map_err(|e| Error::Config(format!("tokenizer.json: {e}"))),
        }
    }
}

/// Qwen2.5-VL's `smart_resize` (factor 28, min 56² px, max 12,845,056 px): (height, width).
fn smart_resize(h: f64, w: f64) -> (usize, usize) {
    const F: f64 = 28.0;
    let (min_px, max_px) = (3136.0, 12_845_056.0);
    let mut hb = (h / F).round().max(1.0) * F;
    let mut wb = (w / F).round().max(1.0) * F;
    if hb * wb > max_px {
        let beta = (h * w / max_px).sqrt();
        hb = ((h / beta / F).floor() * F).max(F);
        wb = ((w / beta / F).floor() * F).max(F);
    } else if hb * wb < min_px {
        let beta = (min_px / (h * w)).sqrt();
        hb = (h * beta / F).ceil() * F;
        wb = (w * beta / F).ceil() * F;
    }
    (hb as usize, wb as usize)
}

/// An image a sample carries.
#[derive(Debug, Clone, PartialEq)]
pub enum SampleImage {
    /// A PIT key view (index into the PIT block's key views).
    KeyView(usize),
    /// An RGB-D frame (index into the case's RGB-D index).
    Frame(u32),
}

/// Auxiliary targets beside a sample.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AuxTargets {
    /// Plane grounding: the plane of the first target action, else of the phase.
    pub active_plane: Option<&'static str>,
    /// Its unit normal, CT LPS.
    pub plane_normal: Option<[f64; 3]>,
    /// Its entry point relative to the knee centre, mm.
    pub plane_entry_rel_mm: Option<[f64; 3]>,
    /// SE(3) consistency: first target position − the blade origin at the window's last
    /// step, both in the target bone's CT frame, mm (MOVE, ALIGN with a tracked blade).
    pub implied_delta_mm: Option<[f64; 3]>,
    /// Smoothness: first target position − the previous action's, mm (both with positions).
    pub delta_prev_mm: Option<[f64; 3]>,
    /// Smoothness: CUT depth − the previous CUT's on the same plane, mm.
    pub delta_prev_depth_mm: Option<f64>,
}

/// One SFT sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Order among the case's kept samples.
    pub index: usize,
    /// The first target action (index into the case's actions).
    pub action_index: usize,
    /// Grid steps of the window, oldest first (the last is the anchor step t).
    pub window_steps: Vec<usize>,
    /// Plane of the resection phase at the anchor step.
    pub phase_plane: Option<&'static str>,
    /// The task intent line.
    pub intent: String,
    /// Images, in placeholder order.
    pub images: Vec<SampleImage>,
    /// The user turn.
    pub prompt: String,
    /// The target block `<AGT>…</AGT>`.
    pub target: String,
    /// Grammar rule the target must parse from.
    pub grammar_root: String,
    /// Actions in the target.
    pub target_actions: usize,
    /// Tokens of the prompt (text and images).
    pub prompt_tokens: usize,
    /// Tokens of the target.
    pub target_tokens: usize,
    /// Auxiliary targets.
    pub aux: AuxTargets,
    /// Curation rules whose flagged steps the window touches (kept unless excluded).
    pub qa_flags: Vec<String>,
}

/// A sample dropped by curation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SampleExclusion {
    /// First target action of the sample.
    pub action_index: usize,
    /// Window steps (first, last).
    pub window: (usize, usize),
    /// The rules it failed, with their measured values and thresholds.
    pub flags: Vec<Flag>,
}

/// Samples of one case and what was left out.
#[derive(Debug, Clone, Default)]
pub struct CaseSamples {
    /// Kept samples.
    pub samples: Vec<Sample>,
    /// Actions that open no sample because a target action did not fit the registry.
    pub skipped_out_of_range: usize,
    /// Samples dropped by `--exclude-failing`.
    pub excluded: Vec<SampleExclusion>,
}

/// Cuts the samples of a prepared case. Windows touching a flag's scope (a step range, or
/// the whole case) carry the rule in `qa_flags`, or are dropped (and listed with the flags)
/// when `exclude` is set.
pub fn case_samples(
    p: &PreparedCase,
    opts: &SampleOptions,
    template: &Template,
    flags: &[Flag],
    exclude: bool,
    counter: &TokenCounter,
) -> Result<CaseSamples> {
    opts.check().map_err(Error::Config)?;
    let tl = &p.aligned.timeline;
    let tokens = &p.tokens;
    let actions = &tokens.actions;
    let reg_path = p.case.path(&p.case.manifest.files.registration);
    let frames = TastFrames::new(&p.preop.registration, &reg_path, tokens.anchor)?;
    let plan = &p.preop.plan;
    let est = TokenEstimate;
    let (cw, ch) = p
        .streams
        .rgbd
        .as_ref()
        .map(|(_, r)| (r.calibration.color.width, r.calibration.color.height))
        .unwrap_or((0, 0));
    let kv = &tokens.pit.images.key_views;
    let mut out = CaseSamples::default();

    for (i, a) in actions.iter().enumerate() {
        let Some(action) = a.action else {
            continue;
        };
        let targets: Vec<_> = actions[i..].iter().take(opts.horizon).collect();
        if targets.iter().any(|r| r.action.is_none()) {
            out.skipped_out_of_range += 1;
            continue;
        }
        // The window ends on the last grid step strictly before the command minus Δt.
        let before = a.t_ns - opts.shift_ns - 1 - tl.grid.start_ns;
        if before < 0 {
            continue;
        }
        let anchor = ((before / tl.grid.step_ns) as usize).min(tl.grid.len - 1);
        let window_steps: Vec<usize> = (0..opts.window_blocks)
            .rev()
            .filter_map(|j| anchor.checked_sub(j * opts.stride_steps))
            .collect();
        let (w0, w1) = (window_steps[0], anchor);
        let hit: Vec<&Flag> = flags
            .iter()
            .filter(|f| f.scope.intersects(w0, w1))
            .collect();
        if exclude && !hit.is_empty() {
            out.excluded.push(SampleExclusion {
                action_index: i,
                window: (w0, w1),
                flags: hit.into_iter().cloned().collect(),
            });
            continue;
        }
        let mut hits: Vec<String> = hit.iter().map(|f| f.rule.clone()).collect();
        hits.dedup();

        // The previous action: the last one issued at or before the anchor step's time.
        let anchor_t = tl.grid.t(anchor);
        let prev = actions[..i].iter().rev().find(|r| r.t_ns <= anchor_t);
        let prev_text = match prev {
            Some(r) if r.action.is_some() => format!("<AGT>{}</AGT>", r.text),
            _ => "<AGT><NA></AGT>".to_string(),
        };
        let phase_plane = tl.phase_plane[anchor];
        let intent = template
            .intent
            .get(phase_plane.unwrap_or("none"))
            .cloned()
            .unwrap_or_default();
        let active_plane = action.plane().or(phase_plane);

        let mut images = Vec::new();
        if opts.key_view
            && let Some(plane) = active_plane
            && let Some(k) = kv
                .iter()
                .enumerate()
                .filter(|(_, v)| v.plane == plane)
                .min_by(|x, y| x.1.offset_mm.abs().total_cmp(&y.1.offset_mm.abs()))
                .map(|(k, _)| k)
        {
            images.push(SampleImage::KeyView(k));
        }
        let mut window_frames: Vec<u32> = Vec::new();
        for &k in &window_steps {
            if let Some(f) = tokens.tast.rgbd_frame[k]
                && window_frames.last() != Some(&f)
            {
                window_frames.push(f);
            }
        }
        let skip = window_frames.len().saturating_sub(opts.max_frames);
        images.extend(window_frames[skip..].iter().map(|&f| SampleImage::Frame(f)));

        let mut window = String::new();
        for &k in &window_steps {
            window.push_str(&tokens.tast.text[k]);
        }
        let prompt = template.render(images.len(), &tokens.pit.text, &intent, &window, &prev_text);
        let mut target = String::from("<AGT>");
        for r in &targets {
            target.push_str(&r.text);
        }
        target.push_str("</AGT>");
        let image_tokens: usize = images
            .iter()
            .map(|im| match im {
                SampleImage::KeyView(k) => {
                    est.image(kv[*k].geometry.width as u32, kv[*k].geometry.height as u32)
                }
                SampleImage::Frame(_) => est.image(cw, ch),
            })
            .sum();
        let prompt_tokens = counter.text(&prompt.replace(&template.image, ""))? + image_tokens;

        // Auxiliary targets.
        let mut aux = AuxTargets {
            active_plane,
            ..Default::default()
        };
        if let Some(pl) = active_plane.and_then(|id| plan.planes.iter().find(|q| q.id == id)) {
            aux.plane_normal = Some(pl.normal);
            aux.plane_entry_rel_mm = Some(tokens.anchor.relative(pl.entry_mm));
        }
        let decoded = action.decode(Some(&tokens.anchor));
        let target_bone = match action {
            Action::Move { bone, .. } => Some(bone),
            Action::Align { plane, .. } => {
                plan.planes.iter().find(|q| q.id == plane).map(|q| q.bone)
            }
            Action::Cut { .. } => None,
        };
        if let (Some(bone), Some(t)) = (target_bone, decoded.target_rel_mm)
            && let Some(blade) = frames.ct_from_blade(tl, bone, anchor)
        {
            let o = tokens.anchor.relative(blade.translation.vector.into());
            aux.implied_delta_mm = Some([t[0] - o[0], t[1] - o[1], t[2] - o[2]]);
        }
        if let Some(pa) = prev.and_then(|r| r.action) {
            let pd = pa.decode(Some(&tokens.anchor));
            if let (Some(t), Some(q)) = (decoded.target_rel_mm, pd.target_rel_mm) {
                aux.delta_prev_mm = Some([t[0] - q[0], t[1] - q[1], t[2] - q[2]]);
            }
            if let (Some(d), Some(e)) = (decoded.depth_mm, pd.depth_mm)
                && decoded.plane == pd.plane
            {
                aux.delta_prev_depth_mm = Some(d - e);
            }
        }
        out.samples.push(Sample {
            index: out.samples.len(),
            action_index: i,
            window_steps,
            phase_plane,
            intent,
            images,
            target_tokens: counter.text(&target)?,
            prompt,
            target,
            grammar_root: a.state.grammar_root(),
            target_actions: targets.len(),
            prompt_tokens,
            aux,
            qa_flags: hits,
        });
    }
    Ok(out)
}

/// Samples packed into one sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Pack {
    /// Indices of the packed samples, in order.
    pub samples: Vec<usize>,
    /// The packed text: the first sample's prompt, then each later sample's prompt without
    /// the PIT block, each followed by its target, windows separated by `<SEP>`.
    pub text: String,
    /// Byte offset where each window starts.
    pub window_starts: Vec<usize>,
    /// Byte ranges of the targets (the supervised spans), `[start, end)`.
    pub supervised: Vec<(usize, usize)>,
    /// Estimated tokens.
    pub tokens: usize,
}

/// Greedy packing in time order without cross-window leakage: a window only follows windows
/// whose targets all end before its own first target (so with horizon H the samples fall
/// into H interleaved chains, k, k + H, k + 2H, …, each packed in order), up to
/// `budget` tokens. A sample over the budget is a pack of its own; none is split.
pub fn pack_samples(
    samples: &[Sample],
    pit_text: &str,
    horizon: usize,
    budget: usize,
    counter: &TokenCounter,
) -> Result<Vec<Pack>> {
    let pit_tokens = counter.text(pit_text)?;
    let mut packs = Vec::new();
    for chain in 0..horizon.max(1) {
        let mut cur: Option<Pack> = None;
        for (k, s) in samples.iter().enumerate() {
            if k % horizon.max(1) != chain {
                continue;
            }
            let own = s.prompt_tokens + s.target_tokens;
            if let Some(p) = cur.as_mut() {
                let extra = own - pit_tokens.min(own) + 1;
                if p.tokens + extra <= budget {
                    p.text.push_str("<SEP>");
                    p.window_starts.push(p.text.len());
                    p.text.push_str(&s.prompt.replacen(pit_text, "", 1));
                    let start = p.text.len();
                    p.text.push_str(&s.target);
                    p.supervised.push((start, p.text.len()));
                    p.samples.push(k);
                    p.tokens += extra;
                    continue;
                }
                packs.push(cur.take().expect("open pack"));
            }
            let mut text = s.prompt.clone();
            let start = text.len();
            text.push_str(&s.target);
            cur = Some(Pack {
                samples: vec![k],
                supervised: vec![(start, text.len())],
                window_starts: vec![0],
                text,
                tokens: own,
            });
        }
        packs.extend(cur);
    }
    packs.sort_by_key(|p| p.samples[0]);
    Ok(packs)
}

/// Relative path (from the dataset root) of a sample image file.
pub fn image_rel_path(case_id: &str, p: &PreparedCase, im: &SampleImage) -> String {
    match im {
        SampleImage::KeyView(k) => {
            let v = &p.tokens.pit.images.key_views[*k];
            let off = v.offset_mm;
            let sign = if off < 0.0 { 'm' } else { 'p' };
            format!(
                "images/{case_id}/pit_{}_{sign}{:.1}mm.png",
                v.plane,
                off.abs()
            )
        }
        SampleImage::Frame(f) => {
            let (index, _) = p.streams.rgbd.as_ref().expect("frames come from the index");
            let fr = &index.frames[*f as usize];
            let ext = fr
                .color
                .extension()
                .and_then(|e| e.to_str())
                .unwrap_or("png")
                .to_ascii_lowercase();
            format!("images/{case_id}/rgb_{:08}.{ext}", fr.counter)
        }
    }
}

/// Writes every image the samples name (atomically; PIT views as encoded, RGB-D colour files
/// copied byte for byte) and returns their manifest entries (hashed from the bytes written),
/// sorted by path.
pub fn write_sample_images(
    dataset: &Path,
    case_id: &str,
    p: &PreparedCase,
    samples: &[Sample],
    limits: &crate::ingest::png_clean::PngLimits,
) -> Result<Vec<super::build::FileEntry>> {
    let mut wanted: BTreeMap<String, &SampleImage> = BTreeMap::new();
    for s in samples {
        for im in &s.images {
            wanted.entry(image_rel_path(case_id, p, im)).or_insert(im);
        }
    }
    // Into a fresh staging folder: the commit removes the case's earlier images.
    let dir = dataset.join("images").join(case_id);
    std::fs::create_dir_all(&dir).at(&dir)?;
    use rayon::prelude::*;
    wanted
        .par_iter()
        .map(|(rel, im)| {
            let dst = dataset.join(rel);
            let frame_bytes;
            let bytes: &[u8] = match im {
                SampleImage::KeyView(k) => &p.tokens.pit.images.key_views[*k].png,
                SampleImage::Frame(f) => {
                    let (index, _) = p.streams.rgbd.as_ref().expect("frames come from the index");
                    let src = &index.frames[*f as usize].color;
                    // Checked in full and without identifying chunks.
                    frame_bytes = crate::ingest::png_clean::read_clean_image(src, limits)?.bytes;
                    &frame_bytes
                }
            };
            crate::fsio::write_atomic(&dst, bytes)?;
            Ok(super::build::FileEntry::from_bytes(rel, case_id, bytes))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture() -> PreparedCase {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny");
        super::super::build::prepare_case(&dir, &mut Default::default()).unwrap()
    }

    /// Ground truth: `fixtures/tiny/ground_truth/actions.json`.
    fn truth_actions() -> Vec<serde_json::Value> {
        let p =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny/ground_truth/actions.json");
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    }

    #[test]
    fn samples_target_the_next_h_true_actions_and_see_only_the_past() {
        let p = fixture();
        let truth = truth_actions();
        let t = Template::default_template();
        for (horizon, shift_ms) in [(3usize, 0i64), (1, 0), (2, 150)] {
            let opts = SampleOptions {
                horizon,
                shift_ns: shift_ms * 1_000_000,
                ..SampleOptions::default()
            };
            let cs = case_samples(&p, &opts, &t, &[], false, &TokenCounter::Estimate).unwrap();
            assert_eq!(cs.samples.len(), truth.len(), "one sample per action");
            let grid = &p.aligned.timeline.grid;
            for s in &cs.samples {
                let i = s.action_index;
                // The target decodes to the true commands i..i+H within half a bin.
                let acts = crate::tokenize::agt::parse_block(&s.target).unwrap();
                assert_eq!(acts.len(), horizon.min(truth.len() - i));
                for (k, a) in acts.iter().enumerate() {
                    let g = &truth[i + k];
                    let d = a.decode(Some(&p.tokens.anchor));
                    assert_eq!(d.primitive, g["command"].as_str().unwrap());
                    if let Some(ct) = d.target_ct_mm {
                        for (c, want) in ct.iter().zip(g["target_mm"].as_array().unwrap()) {
                            assert!((c - want.as_f64().unwrap()).abs() <= 0.125 + 1e-9);
                        }
                    }
                    if let Some(depth) = d.depth_mm {
                        assert!((depth - g["depth_mm"].as_f64().unwrap()).abs() <= 0.05 + 1e-9);
                    }
                }
                // The window ends on the last step before the command's time minus Δt.
                let cmd = truth[i]["t_ns"].as_i64().unwrap();
                let end = grid.t(*s.window_steps.last().unwrap());
                assert!(end < cmd - opts.shift_ns, "window ends before the command");
                assert!(
                    end >= cmd - opts.shift_ns - grid.step_ns,
                    "and no earlier than a step"
                );
                assert_eq!(
                    s.window_steps.len(),
                    opts.window_blocks.min(s.window_steps.len())
                );
                assert!(
                    s.window_steps
                        .windows(2)
                        .all(|w| w[1] - w[0] == opts.stride_steps)
                );
                // No action at or after the command is in the prompt: every <PREV> and the
                // previous block name an action issued by the window's end.
                let issued: Vec<String> = truth
                    .iter()
                    .zip(&p.tokens.actions)
                    .filter(|(g, _)| g["t_ns"].as_i64().unwrap() <= end)
                    .map(|(_, r)| r.text.clone())
                    .collect();
                let prev_block = s
                    .prompt
                    .rsplit("<AGT>")
                    .next()
                    .unwrap()
                    .trim_end_matches("</AGT>");
                assert!(
                    prev_block == "<NA>" || issued.last() == Some(&prev_block.to_string()),
                    "sample {i}: previous block {prev_block} is not the last issued action"
                );
                assert_eq!(s.prompt.matches("<image>").count(), s.images.len());
                assert_eq!(s.grammar_root, p.tokens.actions[i].state.grammar_root());
                crate::tokenize::grammar::accepts(
                    crate::tokenize::grammar::StartState::from_rule_name(&s.grammar_root).unwrap(),
                    &s.target,
                )
                .unwrap();
            }
        }
    }

    #[test]
    fn packs_respect_the_budget_and_never_show_a_window_its_own_future() {
        let p = fixture();
        let t = Template::default_template();
        let opts = SampleOptions::default();
        let cs = case_samples(&p, &opts, &t, &[], false, &TokenCounter::Estimate).unwrap();
        for budget in [2048usize, 8192, 100_000] {
            let packs = pack_samples(
                &cs.samples,
                &p.tokens.pit.text,
                opts.horizon,
                budget,
                &TokenCounter::Estimate,
            )
            .unwrap();
            let mut seen = vec![0; cs.samples.len()];
            for pk in &packs {
                assert!(pk.tokens <= budget || pk.samples.len() == 1);
                for w in pk.samples.windows(2) {
                    let (a, b) = (&cs.samples[w[0]], &cs.samples[w[1]]);
                    assert!(
                        a.action_index + a.target_actions <= b.action_index,
                        "window {} sees targets of window {}'s future",
                        w[1],
                        w[0]
                    );
                }
                for (k, &j) in pk.samples.iter().enumerate() {
                    seen[j] += 1;
                    let (s0, s1) = pk.supervised[k];
                    assert_eq!(&pk.text[s0..s1], cs.samples[j].target);
                }
                assert_eq!(pk.text.matches("<SEP>").count(), pk.samples.len() - 1);
                assert_eq!(pk.text.matches("<PIT>").count(), 1, "PIT once per pack");
            }
            assert!(
                seen.iter().all(|&n| n == 1),
                "every sample in exactly one pack"
            );
        }
    }

    #[test]
    fn curation_flags_exclude_exactly_the_windows_they_touch() {
        let p = fixture();
        let t = Template::default_template();
        let opts = SampleOptions::default();
        let all = case_samples(&p, &opts, &t, &[], false, &TokenCounter::Estimate).unwrap();
        let flag = Flag {
            rule: "cut_tracking_gap".into(),
            scope: super::super::curation::Scope::Steps {
                first: 300,
                last: 340,
            },
            measured: 850.0,
            threshold: 200.0,
            unit: "ms".into(),
            subject: "femur".into(),
        };
        let hit = |s: &Sample| s.window_steps[0] <= 340 && *s.window_steps.last().unwrap() >= 300;
        let want: Vec<usize> = all
            .samples
            .iter()
            .filter(|s| hit(s))
            .map(|s| s.action_index)
            .collect();
        assert!(!want.is_empty());
        let flagged = case_samples(
            &p,
            &opts,
            &t,
            std::slice::from_ref(&flag),
            false,
            &TokenCounter::Estimate,
        )
        .unwrap();
        let f: Vec<usize> = flagged
            .samples
            .iter()
            .filter(|s| !s.qa_flags.is_empty())
            .map(|s| s.action_index)
            .collect();
        assert_eq!(f, want);
        let dropped = case_samples(&p, &opts, &t, &[flag], true, &TokenCounter::Estimate).unwrap();
        let d: Vec<usize> = dropped.excluded.iter().map(|e| e.action_index).collect();
        assert_eq!(d, want);
        assert_eq!(dropped.samples.len() + want.len(), all.samples.len());
        assert!(
            dropped
                .excluded
                .iter()
                .all(|e| e.flags.len() == 1 && e.flags[0].rule == "cut_tracking_gap")
        );
    }

    #[test]
    fn the_default_template_is_valid_and_renders_every_placeholder() {
        let t = Template::default_template();
        let s = t.render(
            2,
            "<PIT></PIT>",
            "Do it.",
            "<TAST></TAST>",
            "<AGT><NA></AGT>",
        );
        assert_eq!(
            s,
            "<image><image><PIT></PIT>\nTask: Do it.\n<TAST></TAST><AGT><NA></AGT>"
        );
        let bad = Template {
            user: t.user.replace("{window}", "{windwo}"),
            ..t.clone()
        };
        assert!(bad.check().unwrap_err().contains("{window}"));
        let unknown = Template {
            user: format!("{}{{phase}}", t.user),
            ..t.clone()
        };
        assert!(
            unknown.check().unwrap_err().contains("{phase}"),
            "{:?}",
            unknown.check()
        );
        let mut no_intent = t.clone();
        no_intent.intent.remove("tibial");
        assert!(no_intent.check().unwrap_err().contains("intent.tibial"));
    }

    /// A byte-level BPE tokenizer.json without merges (one token per byte) whose added tokens
    /// are the registry's: a sample's text then costs exactly one token per registry token
    /// plus one per other byte.
    fn byte_tokenizer(dir: &Path) -> std::path::PathBuf {
        use tokenizers::models::bpe::BPE;
        use tokenizers::pre_tokenizers::byte_level::ByteLevel;
        use tokenizers::{AddedToken, Tokenizer};
        let mut alphabet: Vec<char> = ByteLevel::alphabet().into_iter().collect();
        alphabet.sort_unstable();
        let vocab: tokenizers::models::bpe::Vocab = alphabet
            .iter()
            .enumerate()
            .map(|(i, c)| (c.to_string(), i as u32))
            .collect();
        let bpe = BPE::builder()
            .vocab_and_merges(vocab, vec![])
            .build()
            .unwrap();
        let mut t = Tokenizer::new(bpe);
        t.with_pre_tokenizer(Some(ByteLevel::new(false, true, false)));
        let added: Vec<AddedToken> = crate::tokenize::registry::all_tokens()
            .into_iter()
            .map(|s| AddedToken::from(s, false))
            .collect();
        t.add_tokens(&added);
        let p = dir.join("tokenizer.json");
        t.save(&p, false).unwrap();
        p
    }

    #[test]
    fn a_real_tokenizer_json_counts_the_prompt_exactly() {
        let dir = std::env::temp_dir().join(format!("arthrocut-tok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let counter = TokenCounter::from_file(&byte_tokenizer(&dir)).unwrap();
        assert!(counter.label().starts_with("tokenizer.json blake3:"));
        assert_eq!(
            counter
                .text("<AGT><CUT><PLANE_tibial><DEPTH_0400></AGT>")
                .unwrap(),
            5
        );
        assert_eq!(
            counter.text("Task: cut.").unwrap(),
            10,
            "one token per byte"
        );
        let p = fixture();
        let t = Template::default_template();
        let opts = SampleOptions::default();
        let cs = case_samples(&p, &opts, &t, &[], false, &counter).unwrap();
        let est = TokenEstimate;
        for s in &cs.samples {
            let text = s.prompt.replace(&t.image, "");
            let (mut registry, mut token_bytes, mut rest) = (0, 0, text.as_str());
            while let Some(i) = rest.find('<') {
                let j = rest[i..].find('>').unwrap();
                registry += 1;
                token_bytes += j + 1;
                rest = &rest[i + j + 1..];
            }
            let other = text.len() - token_bytes;
            let images: usize = s
                .images
                .iter()
                .map(|im| match im {
                    SampleImage::KeyView(_) => est.image(128, 128),
                    SampleImage::Frame(_) => {
                        let c = &p.streams.rgbd.as_ref().unwrap().1.calibration.color;
                        est.image(c.width, c.height)
                    }
                })
                .sum();
            assert_eq!(
                s.prompt_tokens,
                registry + other + images,
                "sample {}",
                s.index
            );
        }
        std::fs::remove_dir_all(&dir).ok();
        let bad =
            std::env::temp_dir().join(format!("arthrocut-badtok-{}.json", std::process::id()));
        std::fs::write(&bad, "{\"model\": 3}").unwrap();
        let e = TokenCounter::from_file(&bad).unwrap_err().to_string();
        assert!(e.contains("not a Hugging Face tokenizer.json"), "{e}");
        std::fs::remove_file(&bad).ok();
    }

    #[test]
    fn token_estimate_counts_registry_tokens_text_and_qwen_images() {
        let e = TokenEstimate;
        assert_eq!(e.text("<AGT><CUT><PLANE_tibial><DEPTH_0400></AGT>"), 5);
        assert_eq!(e.text("Task: cut.\n"), 3); // 11 bytes → 3
        assert_eq!(e.text("ab<X>cd"), 3);
        assert_eq!(e.text("a < b > c"), 3, "not a token: spaces inside");
        // 128² → 140² → 25 patches; 640×480 → 644×476 → 23×17.
        assert_eq!(e.image(128, 128), 27);
        assert_eq!(e.image(640, 480), 23 * 17 + 2);
        assert_eq!(smart_resize(20.0, 20.0), (56, 56));
    }
}
