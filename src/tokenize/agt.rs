//! AGT — action-grammar targets: the console's motion commands as binned action tokens,
//! their parser (errors carry the byte offset) and their decoding back to millimetres.
//!
//! Format (no whitespace between tokens; `docs/tokens.md` §AGT):
//! - `<MOVE><FEMUR|TIBIA><POS_x><POS_y><POS_z>` — free motion of the blade to a target;
//! - `<ALIGN><PLANE_p><POS_x><POS_y><POS_z>` — bring the blade onto planned plane `p`;
//! - `<CUT><PLANE_p><DEPTH_d>` — feed the saw `d` mm along plane `p`;
//!
//! a block is `<AGT>` action+ `</AGT>`. Targets are CT LPS mm relative to the plan's knee
//! centre ([`KneeAnchor`]), in the CT frame of the bone the command names.

use serde::Serialize;

use crate::ingest::case::{Bone, PLANE_IDS};
use crate::ingest::console::Command;

use super::registry::{OutOfRange, Quantizer, quantizer};
use super::text::{KneeAnchor, TokenWriter, split_tokens};

/// A binned action: what the policy writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(tag = "primitive", rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Action {
    /// Free motion to `target` (bins of `position_mm`) in `bone`'s CT frame.
    Move {
        /// Frame of the target.
        bone: Bone,
        /// Target bins (x, y, z), knee-relative.
        target: [u32; 3],
    },
    /// Align the blade to `plane`, arriving at `target`.
    Align {
        /// One of [`PLANE_IDS`].
        plane: &'static str,
        /// Target bins (x, y, z), knee-relative.
        target: [u32; 3],
    },
    /// Cut along `plane` to `depth` (a `depth_mm` bin).
    Cut {
        /// One of [`PLANE_IDS`].
        plane: &'static str,
        /// Depth bin.
        depth: u32,
    },
}

/// An action in physical units, as `arthrocut decode` prints it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DecodedAction {
    /// `MOVE`, `ALIGN` or `CUT`.
    pub primitive: &'static str,
    /// Bone of the target frame (MOVE), else `None`.
    pub bone: Option<Bone>,
    /// Plane (ALIGN, CUT), else `None`.
    pub plane: Option<&'static str>,
    /// Target relative to the knee centre, mm (bin centre).
    pub target_rel_mm: Option<[f64; 3]>,
    /// Target in CT LPS mm, when the knee centre is known.
    pub target_ct_mm: Option<[f64; 3]>,
    /// Cut depth, mm (bin centre).
    pub depth_mm: Option<f64>,
}

/// A malformed action text: where it goes wrong and what was expected there.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, thiserror::Error)]
#[error("at byte {offset}: {message}")]
pub struct ParseError {
    /// Byte offset of the offending token (or of the end of the text).
    pub offset: usize,
    /// What is wrong.
    pub message: String,
}

fn pos() -> &'static Quantizer {
    quantizer("position_mm").expect("registry has position_mm")
}

fn depth() -> &'static Quantizer {
    quantizer("depth_mm").expect("registry has depth_mm")
}

/// The plane id whose token is `t` (`<PLANE_tibial>` → `tibial`).
pub fn plane_of_token(t: &str) -> Option<&'static str> {
    let id = t.strip_prefix("<PLANE_")?.strip_suffix('>')?;
    PLANE_IDS.iter().copied().find(|p| *p == id)
}

/// The canonical `&'static str` of a plane id.
pub fn plane_id(id: &str) -> Option<&'static str> {
    PLANE_IDS.iter().copied().find(|p| *p == id)
}

fn bone_token(b: Bone) -> &'static str {
    match b {
        Bone::Femur => "<FEMUR>",
        Bone::Tibia => "<TIBIA>",
    }
}

fn bin3(q: &Quantizer, v: [f64; 3]) -> Result<[u32; 3], OutOfRange> {
    Ok([q.quantize(v[0])?, q.quantize(v[1])?, q.quantize(v[2])?])
}

impl Action {
    /// The action a console command asks for, binned relative to `anchor`. An error names the
    /// field that does not fit the registry (counted in QA, never clipped).
    pub fn from_command(cmd: &Command, anchor: &KneeAnchor) -> Result<Action, OutOfRange> {
        Ok(match cmd {
            Command::Move {
                bone, target_mm, ..
            } => Action::Move {
                bone: *bone,
                target: bin3(pos(), anchor.relative(*target_mm))?,
            },
            Command::Align {
                plane, target_mm, ..
            } => Action::Align {
                plane,
                target: bin3(pos(), anchor.relative(*target_mm))?,
            },
            Command::Cut {
                plane, depth_mm, ..
            } => Action::Cut {
                plane,
                depth: depth().quantize(*depth_mm)?,
            },
        })
    }

    /// `MOVE`, `ALIGN` or `CUT`.
    pub fn primitive(&self) -> &'static str {
        match self {
            Action::Move { .. } => "MOVE",
            Action::Align { .. } => "ALIGN",
            Action::Cut { .. } => "CUT",
        }
    }

    /// The plane the action works on (ALIGN, CUT).
    pub fn plane(&self) -> Option<&'static str> {
        match self {
            Action::Move { .. } => None,
            Action::Align { plane, .. } | Action::Cut { plane, .. } => Some(plane),
        }
    }

    /// Appends the action's tokens.
    pub fn write(&self, w: &mut TokenWriter) {
        match self {
            Action::Move { bone, target } => {
                w.keyword("<MOVE>");
                w.keyword(bone_token(*bone));
                for b in target {
                    w.bin(pos(), *b);
                }
            }
            Action::Align { plane, target } => {
                w.keyword("<ALIGN>");
                w.keyword(&format!("<PLANE_{plane}>"));
                for b in target {
                    w.bin(pos(), *b);
                }
            }
            Action::Cut { plane, depth: d } => {
                w.keyword("<CUT>");
                w.keyword(&format!("<PLANE_{plane}>"));
                w.bin(depth(), *d);
            }
        }
    }

    /// The action's tokens as text.
    pub fn text(&self) -> String {
        let mut w = TokenWriter::with_capacity(5);
        self.write(&mut w);
        w.text
    }

    /// The action in mm (bin centres); CT coordinates when `anchor` is given.
    pub fn decode(&self, anchor: Option<&KneeAnchor>) -> DecodedAction {
        let centre3 = |t: &[u32; 3]| t.map(|b| pos().dequantize(b).unwrap_or(f64::NAN));
        let (bone, plane, target, depth_mm) = match self {
            Action::Move { bone, target } => (Some(*bone), None, Some(centre3(target)), None),
            Action::Align { plane, target } => (None, Some(*plane), Some(centre3(target)), None),
            Action::Cut { plane, depth: d } => (None, Some(*plane), None, depth().dequantize(*d)),
        };
        DecodedAction {
            primitive: self.primitive(),
            bone,
            plane,
            target_rel_mm: target,
            target_ct_mm: target.and_then(|t| anchor.map(|a| a.absolute(t))),
            depth_mm,
        }
    }
}

/// The text of a block of actions: `<AGT>…</AGT>`.
pub fn block_text(actions: &[Action]) -> String {
    let mut w = TokenWriter::with_capacity(2 + 5 * actions.len());
    w.keyword("<AGT>");
    for a in actions {
        a.write(&mut w);
    }
    w.keyword("</AGT>");
    w.text
}

struct Cursor<'a> {
    tokens: Vec<(usize, &'a str)>,
    at: usize,
    end: usize,
}

impl<'a> Cursor<'a> {
    fn peek(&self) -> Option<(usize, &'a str)> {
        self.tokens.get(self.at).copied()
    }

    fn next(&mut self, expected: &str) -> Result<(usize, &'a str), ParseError> {
        let t = self.peek().ok_or_else(|| ParseError {
            offset: self.end,
            message: format!("the text ends where {expected} was expected"),
        })?;
        self.at += 1;
        Ok(t)
    }

    fn bin(&mut self, q: &Quantizer) -> Result<u32, ParseError> {
        let what = format!(
            "a {} token ({} … {})",
            q.name,
            q.token(0),
            q.token(q.bins - 1)
        );
        let (o, t) = self.next(&what)?;
        q.parse_token(t).ok_or_else(|| ParseError {
            offset: o,
            message: format!("{t} is not {what}"),
        })
    }

    fn plane(&mut self) -> Result<&'static str, ParseError> {
        let (o, t) = self.next("a plane token")?;
        plane_of_token(t).ok_or_else(|| ParseError {
            offset: o,
            message: format!(
                "{t} is not a plane token (<PLANE_{}>)",
                PLANE_IDS.join(">, <PLANE_")
            ),
        })
    }

    fn action(&mut self) -> Result<Action, ParseError> {
        let (o, t) = self.next("<MOVE>, <ALIGN> or <CUT>")?;
        let q = pos();
        Ok(match t {
            "<MOVE>" => {
                let (bo, bt) = self.next("<FEMUR> or <TIBIA>")?;
                let bone = match bt {
                    "<FEMUR>" => Bone::Femur,
                    "<TIBIA>" => Bone::Tibia,
                    _ => {
                        return Err(ParseError {
                            offset: bo,
                            message: format!("{bt} is not <FEMUR> or <TIBIA>"),
                        });
                    }
                };
                Action::Move {
                    bone,
                    target: [self.bin(q)?, self.bin(q)?, self.bin(q)?],
                }
            }
            "<ALIGN>" => Action::Align {
                plane: self.plane()?,
                target: [self.bin(q)?, self.bin(q)?, self.bin(q)?],
            },
            "<CUT>" => Action::Cut {
                plane: self.plane()?,
                depth: self.bin(depth())?,
            },
            _ => {
                return Err(ParseError {
                    offset: o,
                    message: format!("{t} is not an action (<MOVE>, <ALIGN> or <CUT>)"),
                });
            }
        })
    }
}

fn cursor(text: &str) -> Result<Cursor<'_>, ParseError> {
    let tokens = split_tokens(text).map_err(|(offset, message)| ParseError { offset, message })?;
    Ok(Cursor {
        tokens,
        at: 0,
        end: text.len(),
    })
}

/// Parses a bare sequence of actions (whitespace between tokens is allowed).
pub fn parse_actions(text: &str) -> Result<Vec<Action>, ParseError> {
    let mut c = cursor(text)?;
    let mut out = Vec::new();
    while c.peek().is_some() {
        out.push(c.action()?);
    }
    if out.is_empty() {
        return Err(ParseError {
            offset: 0,
            message: "no action".into(),
        });
    }
    Ok(out)
}

/// Parses an `<AGT>…</AGT>` block of one or more actions.
pub fn parse_block(text: &str) -> Result<Vec<Action>, ParseError> {
    let mut c = cursor(text)?;
    let (o, t) = c.next("<AGT>")?;
    if t != "<AGT>" {
        return Err(ParseError {
            offset: o,
            message: format!("the block starts with {t}, not <AGT>"),
        });
    }
    let mut out = Vec::new();
    loop {
        match c.peek() {
            Some((o, "</AGT>")) => {
                if out.is_empty() {
                    return Err(ParseError {
                        offset: o,
                        message: "the block holds no action".into(),
                    });
                }
                c.at += 1;
                break;
            }
            _ => out.push(c.action()?),
        }
    }
    if let Some((o, t)) = c.peek() {
        return Err(ParseError {
            offset: o,
            message: format!("{t} after </AGT>"),
        });
    }
    Ok(out)
}

/// Parses either a block or a bare action sequence (what `arthrocut decode` accepts).
pub fn parse_any(text: &str) -> Result<Vec<Action>, ParseError> {
    if text.trim_start().starts_with("<AGT>") {
        parse_block(text)
    } else {
        parse_actions(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn anchor() -> KneeAnchor {
        KneeAnchor {
            knee_centre_mm: [-99.0, 15.0, -405.0],
        }
    }

    #[test]
    fn commands_round_trip_within_half_a_bin() {
        let a = anchor();
        let cmds = [
            Command::Move {
                bone: Bone::Tibia,
                target_mm: [-97.765, -25.535, -413.525],
                plane: None,
                purpose: None,
                frame: Default::default(),
            },
            Command::Align {
                bone: Bone::Femur,
                plane: "distal_femur",
                target_mm: [-97.953, -0.681, -393.345],
                frame: Default::default(),
            },
            Command::Cut {
                bone: Bone::Femur,
                plane: "distal_femur",
                depth_mm: 43.679,
                target_mm: [0.0; 3],
                frame: Default::default(),
            },
        ];
        for c in &cmds {
            let act = Action::from_command(c, &a).unwrap();
            let text = block_text(&[act]);
            assert_eq!(parse_block(&text).unwrap(), vec![act], "{text}");
            let d = act.decode(Some(&a));
            if let Some(t) = d.target_ct_mm {
                for (x, y) in t.iter().zip(c.target_mm()) {
                    assert!((x - y).abs() <= 0.125 + 1e-9, "{d:?}");
                }
            }
            if let Command::Cut { depth_mm, .. } = c {
                assert!((d.depth_mm.unwrap() - depth_mm).abs() <= 0.05 + 1e-9);
            }
        }
        let far = Command::Move {
            bone: Bone::Femur,
            target_mm: [200.0, 0.0, 0.0],
            plane: None,
            purpose: None,
            frame: Default::default(),
        };
        let e = Action::from_command(&far, &a).unwrap_err();
        assert_eq!(e.field, "position_mm");
    }

    #[test]
    fn malformed_texts_are_refused_with_the_offset() {
        let ok = "<AGT><CUT><PLANE_tibial><DEPTH_0100></AGT>";
        assert_eq!(parse_block(ok).unwrap().len(), 1);
        let cases = [
            ("<AGT></AGT>", 5, "no action"),
            (
                "<AGT><CUT><PLANE_knee><DEPTH_0100></AGT>",
                10,
                "not a plane",
            ),
            (
                "<AGT><CUT><PLANE_tibial><DEPTH_1024></AGT>",
                24,
                "not a depth_mm",
            ),
            (
                "<AGT><CUT><PLANE_tibial><POS_0100></AGT>",
                24,
                "not a depth_mm",
            ),
            ("<AGT><JUMP></AGT>", 5, "not an action"),
            ("<AGT><MOVE><BLADE><POS_0000>", 11, "not <FEMUR>"),
            ("<AGT><MOVE><FEMUR><POS_0000>", 28, "text ends"),
            ("<CUT><PLANE_tibial><DEPTH_0100>", 0, "not <AGT>"),
            (
                "<AGT><CUT><PLANE_tibial><DEPTH_0100></AGT><SEP>",
                42,
                "after </AGT>",
            ),
            ("<AGT> x", 6, "outside a token"),
        ];
        for (text, offset, what) in cases {
            let e = parse_block(text).unwrap_err();
            assert_eq!(e.offset, offset, "{text}: {e}");
            assert!(e.message.contains(what), "{text}: {e}");
        }
        assert_eq!(
            parse_any("<MOVE> <FEMUR> <POS_0000> <POS_0512> <POS_1023>").unwrap(),
            vec![Action::Move {
                bone: Bone::Femur,
                target: [0, 512, 1023]
            }]
        );
    }
}
