//! The report's HTML: one self-contained page (inline CSS and SVG, PNGs as `data:` URIs, no
//! script, nothing fetched) with the dataset overview first and a section per case.

use std::fmt::Write as _;

use base64::Engine as _;

use super::data::{CaseData, PitImage, VALID_NAMES};
use super::plots;
use crate::export::curation::{Flag, Scope};

/// Escapes text for HTML element content and attribute values.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

const STYLE: &str = "body{font-family:sans-serif;margin:1.5em;color:#222;max-width:1100px}\
table{border-collapse:collapse;margin:.6em 0}td,th{border:1px solid #ccc;padding:3px 7px;\
font-size:13px;text-align:left}th{background:#f2f2f2}.bad{background:#fde0d0}\
.ok{background:#e2f3e2}section.case{border-top:3px solid #888;margin-top:2em}\
figure{display:inline-block;margin:4px;text-align:center;font-size:11px}\
svg.plot{display:block;margin:.5em 0}.thumbs svg{border:1px solid #aaa}";

/// Per-case QA metrics for the dataset table.
pub struct Metrics {
    /// Steps.
    pub steps: usize,
    /// Duration, s.
    pub duration_s: f64,
    /// % valid per timeline column (ee, femur, tibia, robot).
    pub valid_pct: [f64; 4],
    /// Worst clock-fit residual RMS, ms, and its stream.
    pub worst_clock: (f64, String),
    /// Latency, ms, and its peak correlation.
    pub latency: (f64, f64),
    /// `<OOR>` values and unfit actions.
    pub out_of_range: u64,
}

/// The metrics of one case.
pub fn metrics(c: &CaseData) -> Metrics {
    let tl = &c.timeline;
    let n = tl.step.len();
    let pct = |v: &[bool]| {
        if v.is_empty() {
            0.0
        } else {
            100.0 * v.iter().filter(|b| **b).count() as f64 / v.len() as f64
        }
    };
    let fits = c.record["provenance"]["clocks"]["fits"].as_array();
    let worst_clock = fits
        .into_iter()
        .flatten()
        .map(|f| {
            (
                f["residual_rms_ns"].as_f64().unwrap_or(0.0) * 1e-6,
                f["stream"].as_str().unwrap_or("?").to_string(),
            )
        })
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .unwrap_or((0.0, String::new()));
    let lat = &c.record["provenance"]["latency"];
    let oor = c.record["token_qa"]["out_of_range"]["by_field"]
        .as_object()
        .map_or(0, |m| m.values().filter_map(|v| v.as_u64()).sum());
    let step_s = c.record["grid"]["step_ns"].as_f64().unwrap_or(25e6) * 1e-9;
    Metrics {
        steps: n,
        duration_s: n as f64 * step_s,
        valid_pct: std::array::from_fn(|i| pct(&tl.valid[i])),
        worst_clock,
        latency: (
            lat["latency_ns"].as_f64().unwrap_or(0.0) * 1e-6,
            lat["peak_correlation"].as_f64().unwrap_or(0.0),
        ),
        out_of_range: oor,
    }
}

fn scope_text(s: &Scope) -> String {
    match s {
        Scope::Case => "whole case".into(),
        Scope::Steps { first, last } => format!("steps {first}–{last}"),
    }
}

fn flag_rows(out: &mut String, case: &str, flags: &[Flag], action: &str) {
    for f in flags {
        let _ = write!(
            out,
            "<tr class=\"bad\"><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.3} {}</td><td>{} {:.3} {}</td><td>{}</td></tr>",
            esc(case),
            esc(&f.rule),
            esc(&f.subject),
            scope_text(&f.scope),
            f.measured,
            esc(&f.unit),
            if f.rule.starts_with("min_") || f.rule == "latency_correlation" {
                "≥"
            } else {
                "≤"
            },
            f.threshold,
            esc(&f.unit),
            esc(action)
        );
    }
}

/// The dataset overview: cases × QA metrics, split sizes, exclusions and flags.
pub fn dataset_section(manifest: &serde_json::Value, cases: &[CaseData]) -> String {
    let mut o = String::new();
    o.push_str("<section id=\"dataset\"><h1>Dataset QA report</h1>");
    let _ = write!(
        o,
        "<p>dataset version {}, arthrocut {}, token registry {} ({})</p>",
        manifest["dataset_version"],
        esc(manifest["tool_version"].as_str().unwrap_or("?")),
        manifest["registry_version"],
        esc(manifest["registry_hash"].as_str().unwrap_or("?"))
    );
    o.push_str("<h2>Cases</h2><table id=\"cases-table\"><tr><th>case</th><th>knee</th><th>steps</th><th>duration (s)</th>");
    for n in VALID_NAMES {
        let _ = write!(o, "<th>{n} valid %</th>");
    }
    o.push_str("<th>worst clock residual (ms)</th><th>latency (ms)</th><th>latency r</th><th>&lt;OOR&gt;</th><th>flags</th><th>status</th></tr>");
    for c in cases {
        let m = metrics(c);
        let case_flag = c.flags.iter().any(|f| f.scope == Scope::Case);
        let status = if case_flag {
            "case flagged"
        } else if c.flags.is_empty() {
            "ok"
        } else {
            "steps flagged"
        };
        let _ = write!(
            o,
            "<tr class=\"{}\"><td><a href=\"#case-{id}\">{id}</a></td><td>{}</td><td>{}</td><td>{:.1}</td>",
            if c.flags.is_empty() { "ok" } else { "bad" },
            esc(c.record["knee_side"].as_str().unwrap_or("?")),
            m.steps,
            m.duration_s,
            id = esc(&c.id),
        );
        for v in m.valid_pct {
            let _ = write!(o, "<td>{v:.1}</td>");
        }
        let _ = write!(
            o,
            "<td>{:.3} ({})</td><td>{:.2}</td><td>{:.3}</td><td>{}</td><td>{}</td><td>{status}</td></tr>",
            m.worst_clock.0,
            esc(&m.worst_clock.1),
            m.latency.0,
            m.latency.1,
            m.out_of_range,
            c.flags.len()
        );
    }
    o.push_str("</table>");

    o.push_str("<h2>Splits</h2><table id=\"splits-table\"><tr><th>split</th><th>size</th></tr>");
    match manifest.get("split_sizes") {
        Some(serde_json::Value::Object(m)) if !m.is_empty() => {
            for (k, v) in m {
                let size = match v {
                    serde_json::Value::Array(a) => a.len().to_string(),
                    serde_json::Value::Object(x) => x
                        .get("samples")
                        .or_else(|| x.get("windows"))
                        .or_else(|| x.get("cases"))
                        .map_or_else(
                            || v.to_string(),
                            |s| match s {
                                serde_json::Value::Array(a) => a.len().to_string(),
                                other => other.to_string(),
                            },
                        ),
                    other => other.to_string(),
                };
                let _ = write!(o, "<tr><td>{}</td><td>{}</td></tr>", esc(k), esc(&size));
            }
        }
        _ => o.push_str("<tr><td colspan=\"2\">no splits in manifest.json</td></tr>"),
    }
    o.push_str("</table>");

    o.push_str("<h2>Exclusions and flags</h2><table id=\"exclusions-table\"><tr><th>case</th><th>rule</th><th>subject</th><th>scope</th><th>measured</th><th>threshold</th><th>action</th></tr>");
    let mut rows = 0;
    if let Some(ex) = manifest.get("exclusions").and_then(|e| e.as_array()) {
        for e in ex {
            let f: Option<Flag> = serde_json::from_value(e.clone()).ok();
            let case = e["case_id"].as_str().unwrap_or("?");
            match f {
                Some(f) => flag_rows(&mut o, case, &[f], "excluded"),
                None => {
                    let _ = write!(
                        o,
                        "<tr class=\"bad\"><td>{}</td><td colspan=\"6\">{}</td></tr>",
                        esc(case),
                        esc(&e.to_string())
                    );
                }
            }
            rows += 1;
        }
    }
    for c in cases {
        flag_rows(&mut o, &c.id, &c.flags, "flagged");
        rows += c.flags.len();
    }
    if rows == 0 {
        o.push_str("<tr><td colspan=\"7\">no exclusions, no flags</td></tr>");
    }
    o.push_str("</table></section>");
    o
}

/// A key view with the planned cut drawn: the entry point and the saw travel to the
/// planned depth, projected into the image (both lie in the plane; off-plane views show
/// the projection, dashed).
fn key_view(img: &PitImage, plane: Option<&super::series::PlanePlot>, id: &str) -> String {
    let (w, h) = (img.width.max(1), img.height.max(1));
    let b64 = base64::engine::general_purpose::STANDARD.encode(&img.png);
    let mut o = format!(
        "<svg id=\"{id}\" width=\"{}\" height=\"{}\" viewBox=\"0 0 {w} {h}\" xmlns=\"http://www.w3.org/2000/svg\"><image width=\"{w}\" height=\"{h}\" href=\"data:image/png;base64,{b64}\"/>",
        w * 3 / 2,
        h * 3 / 2
    );
    if let (Some(p), Some(origin)) = (plane, img.origin_lps_mm) {
        let px = |x: [f64; 3]| {
            let d = [x[0] - origin[0], x[1] - origin[1], x[2] - origin[2]];
            let dot = |a: [f64; 3]| d[0] * a[0] + d[1] * a[1] + d[2] * a[2];
            (
                dot(img.u_lps) / img.spacing_mm,
                dot(img.v_lps) / img.spacing_mm,
            )
        };
        let e = p.entry_mm;
        let end = std::array::from_fn(|i| e[i] + p.cut_direction[i] * p.cut_depth_mm);
        let (a, b) = (px(e), px(end));
        let dash = if img.offset_mm.unwrap_or(0.0).abs() > 1e-6 {
            " stroke-dasharray=\"3 2\""
        } else {
            ""
        };
        let _ = write!(
            o,
            "<line class=\"planned-cut\" x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#ff3030\" stroke-width=\"1.5\"{dash}/><circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"2.5\" fill=\"#ffd000\"/>",
            a.0, a.1, b.0, b.1, a.0, a.1
        );
    }
    o.push_str("</svg>");
    o
}

/// One case's section.
pub fn case_section(c: &CaseData) -> String {
    let mut o = String::new();
    let id = esc(&c.id);
    let _ = write!(
        o,
        "<section class=\"case\" id=\"case-{id}\"><h2>Case {id}</h2>"
    );
    if c.series.is_none() {
        o.push_str("<p class=\"bad\">This dataset has no <code>cases/&lt;id&gt;.series.json</code> (built before the report existed): raw stream coverage, clock residuals and tracker RMS are not shown. Rebuild the case to see them.</p>");
    }
    o.push_str("<h3>Stream timeline</h3>");
    o.push_str(&plots::timeline(c));
    o.push_str("<h3>Clocks and latency</h3>");
    o.push_str(&plots::clock_residuals(c));
    let _ = write!(
        o,
        "<table id=\"clocks-{id}\"><tr><th>stream</th><th>evidence</th><th>method</th><th>pairs</th><th>inliers</th><th>residual RMS (ms)</th><th>residual max (ms)</th><th>skew (ppm)</th></tr>"
    );
    for f in c.record["provenance"]["clocks"]["fits"]
        .as_array()
        .into_iter()
        .flatten()
    {
        let _ = write!(
            o,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.3}</td><td>{:.3}</td><td>{:.2}</td></tr>",
            esc(f["stream"].as_str().unwrap_or("")),
            esc(f["evidence"].as_str().unwrap_or("")),
            esc(f["method"].as_str().unwrap_or("")),
            f["pairs"],
            f["inliers"],
            f["residual_rms_ns"].as_f64().unwrap_or(0.0) * 1e-6,
            f["residual_max_ns"].as_f64().unwrap_or(0.0) * 1e-6,
            f["model"]["skew_ppm"].as_f64().unwrap_or(0.0)
        );
    }
    o.push_str("</table>");
    o.push_str(&plots::latency(c));

    o.push_str("<h3>Tracker quality</h3>");
    let m = metrics(c);
    let cuts = c
        .series
        .as_ref()
        .map(|s| s.cuts.clone())
        .unwrap_or_default();
    let _ = write!(
        o,
        "<table id=\"tracker-table-{id}\"><tr><th>column</th><th>valid % (case)</th><th>valid % (CUT steps)</th></tr>"
    );
    for (i, n) in VALID_NAMES.iter().enumerate() {
        let v = &c.timeline.valid[i];
        let (mut all, mut ok) = (0usize, 0usize);
        for cut in &cuts {
            let end = cut.last.min(v.len().saturating_sub(1));
            for &valid in v.iter().take(end + 1).skip(cut.first) {
                all += 1;
                ok += valid as usize;
            }
        }
        let cut_pct = if all == 0 {
            "–".to_string()
        } else {
            format!("{:.1}", 100.0 * ok as f64 / all as f64)
        };
        let _ = write!(
            o,
            "<tr><td>{n}</td><td>{:.1}</td><td>{cut_pct}</td></tr>",
            m.valid_pct[i]
        );
    }
    o.push_str("</table>");
    o.push_str(&plots::tracker_rms(c));

    o.push_str("<h3>Blade against the plane during each CUT</h3>");
    if cuts.is_empty() {
        o.push_str(&plots::empty(
            &format!("blade-{id}-0"),
            "no CUT spans recorded",
        ));
    }
    for (i, cut) in cuts.iter().enumerate() {
        o.push_str(&plots::blade(c, i, &cut.plane, cut.first, cut.last));
    }

    o.push_str(
        "<h3>PIT key views (red: planned cut from the entry point to the planned depth)</h3>",
    );
    let _ = write!(o, "<div class=\"thumbs\" id=\"pit-{id}\">");
    for (i, img) in c.pit.iter().enumerate() {
        let plane = img
            .plane
            .as_ref()
            .and_then(|p| c.series.as_ref()?.planes.iter().find(|q| &q.id == p));
        let caption = match (&img.view, &img.plane) {
            (Some(v), _) => format!("MIP {v}"),
            (_, Some(p)) => format!("{p} {:+.1} mm", img.offset_mm.unwrap_or(0.0)),
            _ => img.kind.clone(),
        };
        let _ = write!(
            o,
            "<figure>{}<figcaption>{}</figcaption></figure>",
            key_view(img, plane, &format!("pit-{id}-{i}")),
            esc(&caption)
        );
    }
    o.push_str("</div>");

    o.push_str("<h3>Tokens</h3>");
    o.push_str(&plots::tokens(c));
    o.push_str(&plots::actions(c));
    let qa = &c.record["token_qa"];
    let _ = write!(
        o,
        "<table id=\"oor-{id}\"><tr><th>field</th><th>&lt;OOR&gt; count</th><th>first value</th></tr>"
    );
    let by = qa["out_of_range"]["by_field"].as_object();
    match by {
        Some(m) if !m.is_empty() => {
            for (k, v) in m {
                let _ = write!(
                    o,
                    "<tr class=\"bad\"><td>{}</td><td>{v}</td><td>{}</td></tr>",
                    esc(k),
                    qa["out_of_range"]["first"][k]
                );
            }
        }
        _ => o.push_str("<tr><td colspan=\"3\">no out-of-range values</td></tr>"),
    }
    let _ = write!(
        o,
        "</table><p>PIT tokens {}, mean TAST tokens {:.1}, TAST steps with &lt;OOR&gt;: {}, safety violations {}</p>",
        qa["pit_tokens"],
        qa["tast_tokens_mean"].as_f64().unwrap_or(0.0),
        c.tast.oor.iter().filter(|n| **n > 0).count(),
        qa["safety_violations"]
    );

    o.push_str("<h3>Curation flags</h3>");
    let _ = write!(
        o,
        "<table id=\"flags-{id}\"><tr><th>case</th><th>rule</th><th>subject</th><th>scope</th><th>measured</th><th>threshold</th><th>action</th></tr>"
    );
    if c.flags.is_empty() {
        o.push_str("<tr><td colspan=\"7\">none</td></tr>");
    }
    flag_rows(&mut o, &c.id, &c.flags, "flagged");
    o.push_str("</table></section>");
    o
}

/// The whole page.
pub fn page(manifest: &serde_json::Value, cases: &[CaseData]) -> String {
    let mut o = String::from("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">");
    o.push_str("<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; style-src 'unsafe-inline'\">");
    o.push_str("<title>arthrocut QA report</title><style>");
    o.push_str(STYLE);
    o.push_str("</style></head><body>");
    o.push_str(&dataset_section(manifest, cases));
    for c in cases {
        o.push_str(&case_section(c));
    }
    o.push_str("</body></html>\n");
    o
}
