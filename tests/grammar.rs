//! The AGT grammar written by `arthrocut grammar` is read by a real parser: the `lark` package
//! (`tests/python/check_grammar.py`; `tests/run.sh` installs it) must agree with the Rust
//! `accepts` and with the expected verdict on a corpus of random valid blocks from every
//! start state and of unsafe or malformed ones.

mod common;

use arthrocut::ingest::case::PLANE_IDS;
use arthrocut::tokenize::grammar::{StartState, accepts};
use arthrocut::tokenize::registry::{Quantizer, quantizer};
use common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn pos() -> &'static Quantizer {
    quantizer("position_mm").unwrap()
}

fn depth() -> &'static Quantizer {
    quantizer("depth_mm").unwrap()
}

/// A bin, the extremes 0 and max a third of the time each.
fn bin(rng: &mut ChaCha8Rng, q: &Quantizer) -> u32 {
    match rng.random_range(0..6) {
        0 | 1 => 0,
        2 | 3 => q.bins - 1,
        _ => rng.random_range(0..q.bins),
    }
}

fn xyz(rng: &mut ChaCha8Rng) -> String {
    (0..3).map(|_| pos().token(bin(rng, pos()))).collect()
}

fn plane(p: &str) -> String {
    format!("<PLANE_{p}>")
}

/// A random valid block of 1–12 actions from `start`.
fn valid_block(rng: &mut ChaCha8Rng, start: StartState) -> String {
    let mut state = start;
    let mut t = String::from("<AGT>");
    for _ in 0..rng.random_range(1..=12) {
        let kinds = if matches!(state, StartState::Aligned(_)) {
            3
        } else {
            2
        };
        match rng.random_range(0..kinds) {
            0 => {
                let bone = if rng.random_bool(0.5) {
                    "<FEMUR>"
                } else {
                    "<TIBIA>"
                };
                t += &format!("<MOVE>{bone}{}", xyz(rng));
                state = StartState::Free;
            }
            1 => {
                let p = PLANE_IDS[rng.random_range(0..PLANE_IDS.len())];
                t += &format!("<ALIGN>{}{}", plane(p), xyz(rng));
                state = StartState::Aligned(p);
            }
            _ => {
                let StartState::Aligned(p) = state else {
                    unreachable!()
                };
                t += &format!("<CUT>{}{}", plane(p), depth().token(bin(rng, depth())));
            }
        }
    }
    t + "</AGT>"
}

struct Case {
    start: StartState,
    text: String,
    accept: bool,
}

fn corpus() -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(20_261_216);
    let mut cases = Vec::new();
    let mut push = |start, text: String, accept| {
        cases.push(Case {
            start,
            text,
            accept,
        })
    };
    let last_pos = pos().token(pos().bins - 1);
    let last_depth = depth().token(depth().bins - 1);
    let beyond_pos = format!("<{}_{}>", pos().prefix, pos().bins);
    let beyond_depth = format!("<{}_{}>", depth().prefix, depth().bins);
    let p0 = pos().token(0);
    for start in StartState::all() {
        for _ in 0..40 {
            let t = valid_block(&mut rng, start);
            push(start, t, true);
        }
        // Extreme bins in every slot.
        for p in PLANE_IDS {
            let t = format!(
                "<AGT><ALIGN>{}{p0}{last_pos}{p0}<CUT>{}{}<CUT>{}{last_depth}</AGT>",
                plane(p),
                plane(p),
                depth().token(0),
                plane(p)
            );
            push(start, t, true);
            // A CUT first is valid exactly from its own aligned state.
            let t = format!("<AGT><CUT>{}{last_depth}</AGT>", plane(p));
            push(start, t, start == StartState::Aligned(p));
        }
        let x = xyz(&mut rng);
        let invalid = [
            // Empty, unterminated, unopened, trailing text.
            "<AGT></AGT>".to_string(),
            "<AGT>".to_string(),
            String::new(),
            format!("<MOVE><FEMUR>{x}</AGT>"),
            format!("<AGT><MOVE><FEMUR>{x}"),
            format!("<AGT><MOVE><FEMUR>{x}</AGT><AGT><MOVE><FEMUR>{x}</AGT>"),
            format!("<AGT><MOVE><FEMUR>{x}</AGT> "),
            // MOVE ends the alignment; ALIGN on Q switches it.
            format!(
                "<AGT><ALIGN>{}{x}<MOVE><TIBIA>{x}<CUT>{}{last_depth}</AGT>",
                plane("tibial"),
                plane("tibial")
            ),
            format!(
                "<AGT><ALIGN>{}{x}<ALIGN>{}{x}<CUT>{}{last_depth}</AGT>",
                plane("tibial"),
                plane("distal_femur"),
                plane("tibial")
            ),
            // Out-of-range and malformed bins.
            format!("<AGT><MOVE><FEMUR>{beyond_pos}{p0}{p0}</AGT>"),
            format!("<AGT><MOVE><FEMUR>{p0}{p0}<POS_9999></AGT>"),
            format!("<AGT><MOVE><FEMUR>{p0}<POS_512>{p0}</AGT>"),
            format!("<AGT><MOVE><FEMUR>{p0}<POS_00000>{p0}</AGT>"),
            format!("<AGT><MOVE><FEMUR>{p0}<POS_-001>{p0}</AGT>"),
            format!("<AGT><MOVE><FEMUR>{p0}<POS_0x12>{p0}</AGT>"),
            format!(
                "<AGT><ALIGN>{}{x}<CUT>{}{beyond_depth}</AGT>",
                plane("tibial"),
                plane("tibial")
            ),
            format!(
                "<AGT><ALIGN>{}{x}<CUT>{}{p0}</AGT>",
                plane("tibial"),
                plane("tibial")
            ),
            format!("<AGT><MOVE><FEMUR><TILT_0000>{p0}{p0}</AGT>"),
            format!("<AGT><MOVE><FEMUR>{p0}{p0}</AGT>"),
            format!("<AGT><MOVE><FEMUR>{x}{p0}</AGT>"),
            // Unknown plane, bone, keyword; malformed tokens and separators.
            format!("<AGT><ALIGN><PLANE_patella>{x}</AGT>"),
            format!("<AGT><ALIGN><PLANE_Tibial>{x}</AGT>"),
            format!("<AGT><ALIGN><PLANE>{x}</AGT>"),
            format!("<AGT><MOVE><PATELLA>{x}</AGT>"),
            format!("<AGT><MOVE>{x}</AGT>"),
            format!("<AGT><MOVE<FEMUR>{x}</AGT>"),
            format!("<AGT><move><FEMUR>{x}</AGT>"),
            format!("<AGT> <MOVE><FEMUR>{x}</AGT>"),
            format!("<AGT><MOVE><FEMUR>{x}<SEP></AGT>"),
            format!("<AGT><MOVE>\u{e9}<FEMUR>{x}</AGT>"),
            format!("<AGT><CUT><PLANE_patella>{last_depth}</AGT>"),
        ];
        for t in invalid {
            push(start, t, false);
        }
    }
    cases
}

#[test]
fn lark_and_accepts_agree_with_the_expected_verdicts() {
    let dir = tempdir();
    let out = dir.path().join("grammars");
    let r = arthrocut(&["grammar", "--out", out.to_str().unwrap()]);
    assert!(r.ok, "{}", r.stderr);
    for name in ["agt.ebnf", "agt.gbnf", "agt.lark"] {
        assert!(out.join(name).is_file(), "{name} missing");
        assert!(r.stdout.contains(name), "{}", r.stdout);
    }
    for p in PLANE_IDS {
        assert!(out.join(format!("agt-aligned-{p}.gbnf")).is_file());
    }
    // Deterministic bytes.
    let again = dir.path().join("again");
    assert!(arthrocut(&["grammar", "--out", again.to_str().unwrap()]).ok);
    assert_eq!(tree(&out), tree(&again));
    for f in tree(&out) {
        assert_eq!(
            std::fs::read(out.join(&f)).unwrap(),
            std::fs::read(again.join(&f)).unwrap(),
            "{}",
            f.display()
        );
    }

    let cases = corpus();
    let (valid, invalid) = cases.iter().partition::<Vec<&Case>, _>(|c| c.accept);
    assert!(valid.len() >= 300 && invalid.len() >= 200);
    for c in &cases {
        let v = accepts(c.start, &c.text);
        assert_eq!(
            v.is_ok(),
            c.accept,
            "accepts({}, {:?}) = {v:?}",
            c.start,
            c.text
        );
    }

    let json: Vec<serde_json::Value> = cases
        .iter()
        .map(|c| serde_json::json!({"start": c.start.rule_name(), "text": c.text, "accept": c.accept}))
        .collect();
    let cases_path = dir.path().join("cases.json");
    std::fs::write(&cases_path, serde_json::to_vec(&json).unwrap()).unwrap();
    let (ok, text) = run_python(
        "check_grammar.py",
        &[out.as_os_str(), cases_path.as_os_str()],
    );
    eprintln!("{text}");
    assert!(ok, "lark disagrees:\n{text}");
    assert!(
        text.contains(&format!("check_grammar: {} strings", cases.len())),
        "{text}"
    );
}

#[test]
fn the_grammar_command_reports_an_unwritable_folder() {
    let dir = tempdir();
    let file = dir.path().join("file");
    std::fs::write(&file, b"x").unwrap();
    let r = arthrocut(&["grammar", "--out", file.to_str().unwrap()]);
    assert!(!r.ok);
    assert!(r.stderr.contains("arthrocut: error:"), "{}", r.stderr);
}

/// Every training target of the fixture case — the block of the next H = 1, 2 and 3 actions
/// from the safety state before the first — is accepted by the Rust check and by both Lark
/// parsers; the same targets with their first ALIGN dropped (a CUT before its ALIGN) or a bin
/// pushed out of range are rejected.
#[test]
fn every_fixture_target_is_accepted_by_lark_and_unsafe_variants_are_not() {
    let dir = tempdir();
    let grammars = dir.path().join("grammars");
    assert!(arthrocut(&["grammar", "--out", grammars.to_str().unwrap()]).ok);
    let tok = dir.path().join("tok");
    let r = arthrocut(&[
        "tokenize",
        fixture().to_str().unwrap(),
        "--out",
        tok.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(tok.join("agt.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let start_of = |row: &serde_json::Value| match row["state"]["state"].as_str().unwrap() {
        "free" => StartState::Free,
        _ => StartState::aligned(row["state"]["plane"].as_str().unwrap()).unwrap(),
    };
    let mut cases = Vec::new();
    for h in 1..=3 {
        for i in 0..rows.len().saturating_sub(h - 1) {
            let body: String = rows[i..i + h]
                .iter()
                .map(|r| r["text"].as_str().unwrap())
                .collect();
            let start = start_of(&rows[i]);
            cases.push((start, format!("<AGT>{body}</AGT>"), true));
            // The same target from a free start, without its ALIGN: a CUT first.
            if body.starts_with("<ALIGN>") {
                let rest = &body[body[1..].find('<').unwrap() + 1..];
                let rest = rest.splitn(5, '>').nth(4).unwrap_or("");
                if rest.starts_with("<CUT>") {
                    cases.push((StartState::Free, format!("<AGT>{rest}</AGT>"), false));
                }
            }
            if body.starts_with("<CUT>") {
                cases.push((StartState::Free, format!("<AGT>{body}</AGT>"), false));
                let over = body.replacen("<DEPTH_", "<DEPTH_9", 1);
                cases.push((start, format!("<AGT>{over}</AGT>"), false));
            }
        }
    }
    let accepted = cases.iter().filter(|c| c.2).count();
    assert!(accepted >= 3 * rows.len() - 3, "{accepted}");
    assert!(cases.len() > accepted + 10);
    for (start, text, ok) in &cases {
        assert_eq!(accepts(*start, text).is_ok(), *ok, "{start} {text}");
    }
    let json: Vec<serde_json::Value> = cases
        .iter()
        .map(|(s, t, a)| serde_json::json!({"start": s.rule_name(), "text": t, "accept": a}))
        .collect();
    let cases_path = dir.path().join("cases.json");
    std::fs::write(&cases_path, serde_json::to_vec(&json).unwrap()).unwrap();
    let (ok, text) = run_python(
        "check_grammar.py",
        &[grammars.as_os_str(), cases_path.as_os_str()],
    );
    eprintln!("{text}");
    assert!(ok, "lark disagrees:\n{text}");
    assert!(
        text.contains(&format!("check_grammar: {} strings", cases.len())),
        "{text}"
    );
}
