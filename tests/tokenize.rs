//! The tokenize stage through the CLI on the fixture case: deterministic token texts, every
//! ground-truth action encoded within half a bin and admissible under the safety mask at its
//! step, tracker dropouts written `<NA>`, and `decode` refusing malformed texts with the byte.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::*;
use serde_json::Value;

fn tokenize(case: &Path, out: &Path) -> String {
    let r = arthrocut(&[
        "tokenize",
        case.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(r.ok, "tokenize failed: {}", r.stderr);
    r.stdout
}

fn lines(p: &Path) -> Vec<String> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect()
}

#[test]
fn token_texts_of_the_fixture_are_byte_identical_across_runs() {
    let dir = tempdir();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    tokenize(&fixture(), &a);
    tokenize(&fixture(), &b);
    let files = tree(&a);
    assert_eq!(files, tree(&b));
    assert!(files.len() >= 10, "{files:?}");
    for f in &files {
        assert!(
            std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(),
            "{} differs between runs",
            f.display()
        );
    }
    // A rerun replaces the folder as a whole and leaves no temporary folder behind.
    tokenize(&fixture(), &a);
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
}

#[test]
fn every_ground_truth_action_is_encoded_and_admissible_at_its_step() {
    let dir = tempdir();
    let out = dir.path().join("tok");
    tokenize(&fixture(), &out);
    let truth: Vec<Value> = serde_json::from_str(
        &std::fs::read_to_string(fixture().join("ground_truth/actions.json")).unwrap(),
    )
    .unwrap();
    let rows: Vec<Value> = lines(&out.join("agt.jsonl"))
        .iter()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), truth.len(), "one AGT row per commanded action");
    let mut worst_mm: f64 = 0.0;
    for (row, t) in rows.iter().zip(&truth) {
        let text = row["text"].as_str().unwrap();
        assert!(
            text.starts_with(&format!("<{}>", t["command"].as_str().unwrap())),
            "{text} vs {t}"
        );
        assert_eq!(
            row["action"]["plane"].as_str(),
            t["plane"].as_str().filter(|_| t["command"] != "MOVE")
        );
        assert!(
            row["violation"].is_null(),
            "ground truth {text} at step {} is not admissible: {}",
            row["step"],
            row["violation"]
        );
        let primitive = row["action"]["primitive"].as_str().unwrap();
        let allowed = row["admissible"]["primitives"].as_array().unwrap();
        assert!(allowed.iter().any(|p| p == primitive), "{row}");
        // Within half a bin of what the console commanded (console values have 3 decimals).
        let err = row["quantization_error_mm"].as_f64().unwrap();
        assert!(err <= 0.125 + 1e-6, "{text}: {err} mm");
        worst_mm = worst_mm.max(err);
        // The decoded text matches the truth too.
        let d = arthrocut(&[
            "decode",
            text,
            "--start",
            &match row["state"]["state"].as_str().unwrap() {
                "free" => "root".to_string(),
                _ => format!("root_aligned_{}", row["state"]["plane"].as_str().unwrap()),
            },
            "--plan",
            fixture().join("plan.json").to_str().unwrap(),
            "--json",
        ]);
        assert!(d.ok, "{}", d.stderr);
        let dec: Vec<Value> = serde_json::from_str(&d.stdout).unwrap();
        if let Some(ct) = dec[0]["target_ct_mm"].as_array() {
            for (x, y) in ct.iter().zip(t["target_mm"].as_array().unwrap()) {
                assert!((x.as_f64().unwrap() - y.as_f64().unwrap()).abs() <= 0.126);
            }
        }
        if let Some(depth) = dec[0]["depth_mm"].as_f64() {
            assert!((depth - t["depth_mm"].as_f64().unwrap()).abs() <= 0.051);
        }
    }
    eprintln!(
        "{} actions, worst quantization error {worst_mm:.4} mm",
        rows.len()
    );
}

#[test]
fn tast_blocks_cover_every_step_and_mark_dropouts_na() {
    let dir = tempdir();
    let out = dir.path().join("tok");
    let summary = tokenize(&fixture(), &out);
    let tast = lines(&out.join("tast.tsv"));
    assert_eq!(tast[0], "step\tt_ns\ttokens\trgbd_frame\ttext");
    let mut groups_na: BTreeMap<&str, usize> = BTreeMap::new();
    let mut tokens = Vec::new();
    for (k, l) in tast[1..].iter().enumerate() {
        let cols: Vec<&str> = l.split('\t').collect();
        assert_eq!(cols[0], k.to_string());
        let text = cols[4];
        // A referenced frame goes with a depth summary, and only then.
        assert_eq!(cols[3].is_empty(), text.contains("<RGBD><NA>"), "step {k}");
        assert!(
            text.starts_with("<TAST><FEMUR>") && text.ends_with("</TAST>"),
            "{text}"
        );
        let n: usize = cols[2].parse().unwrap();
        assert_eq!(n, text.matches('<').count(), "token count of step {k}");
        tokens.push(n);
        for g in ["FEMUR", "TIBIA", "JOINT", "BLADE", "ROBOT", "RGBD", "PREV"] {
            if text.contains(&format!("<{g}><NA>")) {
                *groups_na.entry(g).or_default() += 1;
            }
        }
    }
    // The fixture has tracker dropouts: some steps lose the femur or tibia, never silently.
    let dropouts: Value = serde_json::from_str(
        &std::fs::read_to_string(fixture().join("ground_truth/dropouts.json")).unwrap(),
    )
    .unwrap();
    assert!(!dropouts.as_array().unwrap().is_empty());
    assert!(
        groups_na.get("FEMUR").copied().unwrap_or(0) + groups_na.get("TIBIA").copied().unwrap_or(0)
            > 0,
        "{groups_na:?}"
    );
    // Only the first steps (before any action) have no previous action.
    assert!(tast[1].contains("<PREV><NA>"));
    let qa: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("qa.json")).unwrap()).unwrap();
    for (g, n) in &groups_na {
        if *g != "PREV" {
            assert_eq!(qa["missing"][g].as_u64(), Some(*n as u64), "{g}");
        }
    }
    assert!(summary.contains("TAST blocks"), "{summary}");
    eprintln!(
        "{} steps, {:.1} tokens per block, <NA> groups {groups_na:?}",
        tokens.len(),
        tokens.iter().sum::<usize>() as f64 / tokens.len() as f64
    );
}

#[test]
fn decode_prints_millimetres_and_refuses_malformed_text_with_the_byte() {
    let ok = arthrocut(&[
        "decode",
        "<AGT><MOVE><FEMUR><POS_0512><POS_0000><POS_1023></AGT>",
    ]);
    assert!(ok.ok, "{}", ok.stderr);
    assert!(
        ok.stdout
            .contains("MOVE femur target (0.125, -127.875, 127.875) mm"),
        "{}",
        ok.stdout
    );
    let cases = [
        (
            "<AGT><CUT><PLANE_tibial><DEPTH_1024></AGT>",
            "byte 24: <DEPTH_1024> is not a depth_mm token",
        ),
        ("<AGT><MOVE><FEMUR><POS_0512>", "byte 28: the text ends"),
        (
            "<AGT><CUT><PLANE_tibial><DEPTH_0100></AGT>",
            "without a preceding ALIGN",
        ),
        (
            "<AGT><ALIGN><PLANE_tibial><POS_0512><POS_0512><POS_0512><MOVE><TIBIA><POS_0512><POS_0512><POS_0512><CUT><PLANE_tibial><DEPTH_0100></AGT>",
            "action 3",
        ),
    ];
    for (text, want) in cases {
        let r = arthrocut(&["decode", text]);
        assert!(!r.ok, "{text} accepted");
        assert!(r.stderr.contains(want), "{text}: {}", r.stderr);
    }
    // From an aligned start state the lone CUT is fine.
    let r = arthrocut(&[
        "decode",
        "<CUT><PLANE_tibial><DEPTH_0100>",
        "--start",
        "root_aligned_tibial",
    ]);
    assert!(r.ok, "{}", r.stderr);
    assert!(
        r.stdout.contains("CUT tibial depth 10.05 mm"),
        "{}",
        r.stdout
    );
}

/// The TAST blade group agrees with the timeline's blade-to-plane distance (itself checked
/// against the generator's truth in tests/align.rs) to within half a `plane_distance_mm` bin,
/// and during every CUT the blade reads on the plane.
#[test]
fn tast_blade_distances_match_the_timeline_within_half_a_bin() {
    use arthrocut::ingest::case_streams::{Case, read_streams};
    use arthrocut::tokenize::registry::quantizer;
    let case = Case::open(&fixture()).unwrap();
    let preop = arthrocut::ingest::preop::read_preop(&case, &Default::default()).unwrap();
    let streams = read_streams(&case).unwrap();
    let aligned = arthrocut::align::run::align_case(
        &case,
        &streams,
        &preop.plan,
        &preop.registration,
        &Default::default(),
    )
    .unwrap();
    let tokens = arthrocut::tokenize::run::tokenize_case(
        &case,
        &streams,
        &preop,
        &aligned,
        &Default::default(),
    )
    .unwrap();
    let dist = quantizer("plane_distance_mm").unwrap();
    let (mut compared, mut worst) = (0, 0.0f64);
    for (k, text) in tokens.tast.text.iter().enumerate() {
        let Some(bp) = aligned.timeline.blade_plane[k] else {
            assert!(text.contains("<BLADE><NA>"), "step {k}: {text}");
            continue;
        };
        let group = &text[text.find("<BLADE>").unwrap()..text.find("<ROBOT>").unwrap()];
        assert!(
            group.starts_with(&format!("<BLADE><PLANE_{}>", bp.plane)),
            "{group}"
        );
        if group.ends_with("<FAR>") {
            assert!(
                bp.distance_mm.abs() > 25.6 || bp.angle_deg > 12.8,
                "step {k}: {bp:?}"
            );
            continue;
        }
        let tok = &group[group.find("<DIST_").unwrap()..];
        let tok = &tok[..=tok.find('>').unwrap()];
        let d = dist.dequantize(dist.parse_token(tok).unwrap()).unwrap();
        worst = worst.max((d - bp.distance_mm).abs());
        compared += 1;
    }
    assert!(compared > 300, "{compared}");
    assert!(worst <= 0.05 + 1e-9, "worst {worst} mm");
    // At each CUT the blade is on its plane within the cut tolerance.
    for row in &tokens.actions {
        if let Some(arthrocut::tokenize::agt::Action::Cut { plane, .. }) = row.action {
            let bp = aligned.timeline.blade_plane[row.step].unwrap();
            assert_eq!(bp.plane, plane);
            assert!(bp.distance_mm.abs() < 1.0 && bp.angle_deg < 2.0, "{bp:?}");
        }
    }
    eprintln!("{compared} steps compared, worst {worst:.4} mm");
}

/// A console that logs command targets in the robot base frame (`"frame": "base"`) gives
/// the actions of one that logs them in the bone's CT frame: the tokenizer puts them into
/// the CT through the aligned bone pose and the registration.
#[test]
fn robot_base_command_targets_give_the_actions_of_ct_targets() {
    use arthrocut::export::build::prepare_case;
    let tmp = tempdir();
    let base = tmp.path().join("base");
    synth_tiny(&base, &["--commands-in-base-frame"]);
    let text = std::fs::read_to_string(base.join("console/console.jsonl")).unwrap();
    assert!(text.contains(r#""frame":"base""#));
    let ct = prepare_case(&fixture(), &mut Default::default()).unwrap();
    let b = prepare_case(&base, &mut Default::default()).unwrap();
    let (ra, rb) = (&ct.tokens.actions, &b.tokens.actions);
    assert_eq!(ra.len(), rb.len());
    assert!(ra.len() >= 20);
    let mut worst: f64 = 0.0;
    let mut unconverted = 0;
    for (x, y) in ra.iter().zip(rb) {
        assert_eq!((x.step, x.primitive), (y.step, y.primitive));
        if let Some(why) = &y.unconverted {
            // The generator occludes the femur marker around the third cut.
            assert!(why.contains("not tracked within 100 ms"), "{why}");
            unconverted += 1;
            continue;
        }
        let decode = |r: &arthrocut::tokenize::run::ActionRow,
                      p: &arthrocut::export::build::PreparedCase| {
            r.action
                .unwrap()
                .decode(Some(&p.tokens.anchor))
                .target_ct_mm
        };
        if let (Some(p), Some(q)) = (decode(x, &ct), decode(y, &b)) {
            for k in 0..3 {
                worst = worst.max((p[k] - q[k]).abs());
            }
        }
    }
    eprintln!("largest CT target difference: {worst:.3} mm; {unconverted} not converted");
    assert_eq!(b.tokens.qa.commands_unconverted, unconverted);
    assert!(unconverted <= 2, "{unconverted}");
    assert!(worst < 1.0, "{worst} mm");
}
