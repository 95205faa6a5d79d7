//! The report's plots as inline SVG (plotters' SVG backend, text as SVG `<text>`, no font
//! files). Each function returns one `<svg id=…>` element; times are seconds from the
//! case's first grid step on the reference clock.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::data::{CaseData, VALID_NAMES};
use crate::export::curation::Scope;

type Draw<'a> = DrawingArea<SVGBackend<'a>, Shift>;
type PlotResult = std::result::Result<(), Box<dyn std::error::Error>>;

const FONT: &str = "sans-serif";
const BLUE_: RGBColor = RGBColor(31, 119, 180);
const ORANGE_: RGBColor = RGBColor(255, 127, 14);
const GREEN_: RGBColor = RGBColor(44, 160, 44);
const RED_: RGBColor = RGBColor(214, 39, 40);
const PURPLE_: RGBColor = RGBColor(148, 103, 189);
const GREY_: RGBColor = RGBColor(170, 170, 170);
/// Series colours in order.
pub const PALETTE: [RGBColor; 5] = [BLUE_, ORANGE_, GREEN_, RED_, PURPLE_];

/// Renders `draw` into an SVG string of `w`×`h` pixels with `id` on the root element; a
/// drawing error becomes a visible note instead of the plot.
fn svg(id: &str, w: u32, h: u32, draw: impl FnOnce(&Draw) -> PlotResult) -> String {
    let mut s = String::new();
    let outcome = {
        let root = SVGBackend::with_string(&mut s, (w, h)).into_drawing_area();
        let r = root
            .fill(&WHITE)
            .map_err(Into::into)
            .and_then(|_| draw(&root));
        r.and_then(|_| root.present().map_err(Into::into))
    };
    match outcome {
        Ok(()) => s.replacen("<svg ", &format!("<svg id=\"{id}\" class=\"plot\" "), 1),
        Err(e) => format!(
            "<svg id=\"{id}\" class=\"plot\" width=\"{w}\" height=\"40\" xmlns=\"http://www.w3.org/2000/svg\"><text x=\"4\" y=\"20\">plot failed: {}</text></svg>",
            super::page::esc(&e.to_string())
        ),
    }
}

/// A "no data" placeholder with `id`.
pub fn empty(id: &str, why: &str) -> String {
    format!(
        "<svg id=\"{id}\" class=\"plot\" width=\"600\" height=\"30\" xmlns=\"http://www.w3.org/2000/svg\"><text x=\"4\" y=\"20\" font-family=\"sans-serif\" font-size=\"13\">{}</text></svg>",
        super::page::esc(why)
    )
}

fn bounds(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in v.filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad, hi + pad)
}

/// Runs of `true` in `v` as `(first, last)` index pairs.
fn runs(v: impl Iterator<Item = bool>) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    let mut n = 0;
    for (i, b) in v.enumerate() {
        n = i + 1;
        match (b, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                out.push((s, i - 1));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, n - 1));
    }
    out
}

/// Colour of an action primitive.
pub fn primitive_colour(p: &str) -> RGBColor {
    match p {
        "MOVE" => BLUE_,
        "ALIGN" => GREEN_,
        "CUT" => RED_,
        _ => GREY_,
    }
}

/// The stream timeline: raw coverage of every stream (gaps red, dropped frames black), grid
/// validity per column, the phases as a Gantt row, the actions as markers and the curation
/// flags.
pub fn timeline(c: &CaseData) -> String {
    let tl = &c.timeline;
    let Some(&t0) = tl.t_ns.first() else {
        return empty(&format!("timeline-{}", c.id), "empty timeline");
    };
    let step_s = tl.t_ns.get(1).map_or(0.025, |t1| (t1 - t0) as f64 * 1e-9);
    let sec = |t: i64| (t - t0) as f64 * 1e-9;
    let dur = sec(*tl.t_ns.last().unwrap_or(&t0)) + step_s;
    let mut rows: Vec<String> = Vec::new();
    if let Some(s) = &c.series {
        rows.extend(s.streams.iter().map(|s| format!("{} (samples)", s.name)));
    }
    rows.extend(VALID_NAMES.iter().map(|n| format!("{n} (grid)")));
    rows.extend(["rgbd (grid)", "phases", "actions", "flags"].map(String::from));
    let n = rows.len();
    let height = 40 + 22 * n as u32 + 40;
    let label_w = dur * 0.2;
    svg(&format!("timeline-{}", c.id), 1000, height, |root| {
        let mut ch = ChartBuilder::on(root)
            .caption("Streams on the reference clock", (FONT, 16).into_font())
            .margin(8)
            .x_label_area_size(30)
            .build_cartesian_2d(-label_w..dur * 1.01, 0f64..n as f64)?;
        ch.configure_mesh()
            .disable_y_mesh()
            .y_labels(0)
            .x_desc("time (s)")
            .draw()?;
        // Row i spans [n − i − 1, n − i].
        let y = |i: usize| (n - i - 1) as f64;
        let label = TextStyle::from((FONT, 12).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
        for (i, r) in rows.iter().enumerate() {
            ch.draw_series(std::iter::once(Text::new(
                r.clone(),
                (-label_w * 0.98, y(i) + 0.5),
                label.clone(),
            )))?;
        }
        let bar = |i: usize, a: f64, b: f64, colour: ShapeStyle| {
            Rectangle::new(
                [(a, y(i) + 0.15), (b.max(a + step_s * 0.5), y(i) + 0.85)],
                colour,
            )
        };
        let mut row = 0;
        if let Some(s) = &c.series {
            for st in &s.streams {
                ch.draw_series(std::iter::once(bar(
                    row,
                    sec(st.first_ns),
                    sec(st.last_ns),
                    GREY_.mix(0.4).filled(),
                )))?;
                ch.draw_series(
                    st.gaps_ns
                        .iter()
                        .map(|g| bar(row, sec(g[0]), sec(g[1]), RED_.filled())),
                )?;
                ch.draw_series(st.dropped_ns.iter().map(|&t| {
                    PathElement::new(
                        vec![(sec(t), y(row) + 0.05), (sec(t), y(row) + 0.95)],
                        BLACK.stroke_width(2),
                    )
                }))?;
                row += 1;
            }
        }
        let t_of = |k: usize| sec(tl.t_ns[k]);
        // One coverage row per pose stream, then RGB-D: green where valid, gaps in red.
        let coverage = tl
            .valid
            .iter()
            .map(|v| (v, RED_.filled()))
            .chain(std::iter::once((&tl.rgbd, RED_.mix(0.7).filled())));
        for (valid, gap) in coverage {
            ch.draw_series(std::iter::once(bar(
                row,
                0.0,
                dur,
                GREEN_.mix(0.35).filled(),
            )))?;
            ch.draw_series(
                runs(valid.iter().map(|b| !b))
                    .into_iter()
                    .map(|(a, b)| bar(row, t_of(a), t_of(b) + step_s, gap)),
            )?;
            row += 1;
        }
        // Phases: one bar per run of the same plane.
        let mut k = 0;
        let mut colour = 0;
        while k < tl.phase.len() {
            let p = tl.phase[k].clone();
            let mut e = k;
            while e + 1 < tl.phase.len() && tl.phase[e + 1] == p {
                e += 1;
            }
            if let Some(p) = p {
                let col = PALETTE[colour % PALETTE.len()];
                colour += 1;
                ch.draw_series(std::iter::once(bar(
                    row,
                    t_of(k),
                    t_of(e) + step_s,
                    col.mix(0.6).filled(),
                )))?;
                ch.draw_series(std::iter::once(Text::new(
                    p,
                    (t_of(k), y(row) + 0.5),
                    label.clone(),
                )))?;
            }
            k = e + 1;
        }
        row += 1;
        ch.draw_series(c.actions.iter().filter(|a| a.step >= 0).map(|a| {
            let x = step_s * a.step as f64;
            let col = primitive_colour(&a.primitive);
            EmptyElement::at((x, y(row) + 0.5)) + TriangleMarker::new((0, 0), 5, col.filled())
        }))?;
        row += 1;
        for f in &c.flags {
            match f.scope {
                Scope::Case => {
                    ch.draw_series(std::iter::once(bar(row, 0.0, dur, ORANGE_.filled())))?;
                }
                Scope::Steps { first, last } => {
                    ch.draw_series(std::iter::once(bar(
                        row,
                        step_s * first as f64,
                        step_s * (last + 1) as f64,
                        ORANGE_.filled(),
                    )))?;
                }
            }
        }
        Ok(())
    })
}

/// Lines of `(x, y)` per named series with a legend.
fn lines(
    id: &str,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[(String, Vec<(f64, f64)>)],
    shade: &[(f64, f64)],
    x_range: Option<(f64, f64)>,
) -> String {
    if series.iter().all(|s| s.1.is_empty()) {
        return empty(id, &format!("{title}: no data"));
    }
    let (x0, x1) = x_range
        .filter(|r| r.1 > r.0)
        .unwrap_or_else(|| bounds(series.iter().flat_map(|s| s.1.iter().map(|p| p.0))));
    let (y0, y1) = bounds(series.iter().flat_map(|s| s.1.iter().map(|p| p.1)));
    svg(id, 760, 280, |root| {
        let mut ch = ChartBuilder::on(root)
            .caption(title, (FONT, 15).into_font())
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        ch.configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .light_line_style(WHITE)
            .draw()?;
        ch.draw_series(
            shade
                .iter()
                .map(|&(a, b)| Rectangle::new([(a, y0), (b, y1)], ORANGE_.mix(0.25).filled())),
        )?;
        for (i, (name, pts)) in series.iter().enumerate() {
            let col = PALETTE[i % PALETTE.len()];
            // Break the line where x jumps by more than 5 median spacings (missing data).
            let mut dx: Vec<f64> = pts.windows(2).map(|w| w[1].0 - w[0].0).collect();
            dx.sort_by(f64::total_cmp);
            let gap = dx
                .get(dx.len() / 2)
                .map_or(f64::INFINITY, |m| (m * 5.0).max(1e-9));
            let mut pieces: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
            for w in pts.iter() {
                let last = pieces.last_mut().expect("one piece");
                if last.last().is_some_and(|p: &(f64, f64)| w.0 - p.0 > gap) {
                    pieces.push(vec![*w]);
                } else {
                    last.push(*w);
                }
            }
            let mut first = true;
            for piece in pieces {
                if piece.len() == 1 {
                    ch.draw_series(std::iter::once(Circle::new(piece[0], 2, col.filled())))?;
                    continue;
                }
                let s = ch.draw_series(LineSeries::new(piece, col.stroke_width(1)))?;
                if first {
                    s.label(name.clone()).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], col.stroke_width(2))
                    });
                    first = false;
                }
            }
        }
        ch.configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 12).into_font())
            .draw()?;
        Ok(())
    })
}

fn t0(c: &CaseData) -> i64 {
    c.timeline.t_ns.first().copied().unwrap_or(0)
}

/// Clock-fit residuals of every fitted stream, ms.
pub fn clock_residuals(c: &CaseData) -> String {
    let id = format!("clock-{}", c.id);
    let Some(s) = &c.series else {
        return empty(
            &id,
            "no cases/<id>.series.json: clock residuals not recorded",
        );
    };
    let t0 = t0(c);
    let series: Vec<(String, Vec<(f64, f64)>)> = s
        .clock_residuals
        .iter()
        .map(|r| {
            (
                format!("{}: {}", r.stream, r.meaning),
                r.t_ns
                    .iter()
                    .zip(&r.residual_ns)
                    .map(|(&t, &v)| ((t - t0) as f64 * 1e-9, v * 1e-6))
                    .collect(),
            )
        })
        .collect();
    lines(
        &id,
        "Clock-fit residuals",
        "time (s)",
        "residual (ms)",
        &series,
        &[],
        None,
    )
}

/// The latency cross-correlation curve with its peak.
pub fn latency(c: &CaseData) -> String {
    let id = format!("latency-{}", c.id);
    let lat = &c.record["provenance"]["latency"];
    let curve: Vec<(f64, f64)> = lat["coarse_curve"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|p| Some((p[0].as_f64()? * 1e-6, p[1].as_f64()?)))
        .collect();
    if curve.is_empty() {
        return empty(&id, "no latency curve in the case record");
    }
    let peak = (
        lat["latency_ns"].as_f64().unwrap_or(0.0) * 1e-6,
        lat["peak_correlation"].as_f64().unwrap_or(0.0),
    );
    let (x0, x1) = bounds(curve.iter().map(|p| p.0));
    let (y0, y1) = bounds(curve.iter().map(|p| p.1).chain([peak.1]));
    svg(&id, 760, 280, |root| {
        let mut ch = ChartBuilder::on(root)
            .caption(
                "Tracker–robot latency: angular-speed cross-correlation",
                (FONT, 15).into_font(),
            )
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        ch.configure_mesh()
            .x_desc("lag (ms)")
            .y_desc("correlation")
            .light_line_style(WHITE)
            .draw()?;
        ch.draw_series(LineSeries::new(curve.clone(), BLUE_.stroke_width(1)))?;
        ch.draw_series(std::iter::once(Circle::new(peak, 5, RED_.filled())))?;
        ch.draw_series(std::iter::once(Text::new(
            format!("peak {:.1} ms, r = {:.3}", peak.0, peak.1),
            peak,
            TextStyle::from((FONT, 12).into_font()).pos(Pos::new(HPos::Left, VPos::Bottom)),
        )))?;
        Ok(())
    })
}

/// The tracker's RMS marker error per tool over time.
pub fn tracker_rms(c: &CaseData) -> String {
    let id = format!("tracker-{}", c.id);
    let Some(s) = &c.series else {
        return empty(&id, "no cases/<id>.series.json: tracker RMS not recorded");
    };
    let t0 = t0(c);
    let series: Vec<(String, Vec<(f64, f64)>)> = s
        .tracker_rms
        .iter()
        .map(|r| {
            (
                r.tool.clone(),
                r.t_ns
                    .iter()
                    .zip(&r.rms_mm)
                    .map(|(&t, &v)| ((t - t0) as f64 * 1e-9, f64::from(v)))
                    .collect(),
            )
        })
        .collect();
    lines(
        &id,
        "Tracker RMS marker error",
        "time (s)",
        "RMS (mm)",
        &series,
        &[],
        None,
    )
}

/// Blade distance and angle to the plane during one CUT (±0.5 s), flagged steps shaded.
pub fn blade(c: &CaseData, index: usize, plane: &str, first: usize, last: usize) -> String {
    let id = format!("blade-{}-{index}", c.id);
    let tl = &c.timeline;
    let t0 = t0(c);
    let step_ns = tl.t_ns.get(1).map_or(25_000_000, |t| t - t0);
    let margin = (500_000_000 / step_ns.max(1)) as usize;
    let a = first.saturating_sub(margin);
    let b = (last + margin).min(tl.t_ns.len().saturating_sub(1));
    let sec = |k: usize| (tl.t_ns[k] - t0) as f64 * 1e-9;
    let pick = |v: &[Option<f64>]| -> Vec<(f64, f64)> {
        (a..=b)
            .filter(|&k| tl.phase[k].as_deref() == Some(plane))
            .filter_map(|k| v[k].map(|x| (sec(k), x)))
            .collect()
    };
    let shade: Vec<(f64, f64)> = c
        .flags
        .iter()
        .filter_map(|f| match f.scope {
            Scope::Steps {
                first: fa,
                last: fb,
            } if fa <= b && a <= fb => Some((sec(fa.max(a)), sec(fb.min(b)))),
            _ => None,
        })
        .collect();
    lines(
        &id,
        &format!(
            "CUT {plane} (steps {first}–{last}, {:.2}–{:.2} s): blade vs plane (orange: flagged)",
            sec(first),
            sec(last)
        ),
        "time (s)",
        "mm / deg",
        &[
            ("distance (mm)".into(), pick(&tl.blade_distance_mm)),
            ("angle (deg)".into(), pick(&tl.blade_angle_deg)),
        ],
        &shade,
        Some((sec(a), sec(b))),
    )
}

/// Tokens per TAST block, with `<OOR>` counts.
pub fn tokens(c: &CaseData) -> String {
    let id = format!("tokens-{}", c.id);
    let tl = &c.timeline;
    let t0 = t0(c);
    let sec = |k: usize| tl.t_ns.get(k).map_or(0.0, |t| (t - t0) as f64 * 1e-9);
    let per_step: Vec<(f64, f64)> = c
        .tast
        .tokens
        .iter()
        .enumerate()
        .map(|(k, &n)| (sec(k), f64::from(n)))
        .collect();
    let oor: Vec<(f64, f64)> = c
        .tast
        .oor
        .iter()
        .enumerate()
        .filter(|(_, n)| **n > 0)
        .map(|(k, &n)| (sec(k), f64::from(n)))
        .collect();
    let mut series = vec![("tokens per TAST block".to_string(), per_step)];
    if !oor.is_empty() {
        series.push(("<OOR> tokens".into(), oor));
    }
    lines(
        &id,
        "Tokens per sample step",
        "time (s)",
        "tokens",
        &series,
        &[],
        None,
    )
}

/// Histogram of the AGT actions by primitive (safety violations stacked in red).
pub fn actions(c: &CaseData) -> String {
    let id = format!("actions-{}", c.id);
    let kinds = ["MOVE", "ALIGN", "CUT"];
    let count = |k: &str, v: bool| {
        c.actions
            .iter()
            .filter(|a| a.primitive == k && a.violation.is_some() == v)
            .count()
    };
    let max = kinds
        .iter()
        .map(|k| count(k, false) + count(k, true))
        .max()
        .unwrap_or(0)
        .max(1);
    svg(&id, 420, 240, |root| {
        let mut ch = ChartBuilder::on(root)
            .caption("Actions (red: safety violation)", (FONT, 15).into_font())
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(40)
            .build_cartesian_2d(0f64..3f64, 0f64..max as f64 * 1.15)?;
        ch.configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_desc("count")
            .draw()?;
        for (i, k) in kinds.iter().enumerate() {
            let (ok, bad) = (count(k, false) as f64, count(k, true) as f64);
            let x = i as f64;
            ch.draw_series([
                Rectangle::new(
                    [(x + 0.2, 0.0), (x + 0.8, ok)],
                    primitive_colour(k).filled(),
                ),
                Rectangle::new([(x + 0.2, ok), (x + 0.8, ok + bad)], RED_.mix(0.5).filled()),
            ])?;
            ch.draw_series(std::iter::once(Text::new(
                format!("{k} {}", ok + bad),
                (x + 0.5, ok + bad),
                TextStyle::from((FONT, 12).into_font()).pos(Pos::new(HPos::Center, VPos::Bottom)),
            )))?;
        }
        Ok(())
    })
}
