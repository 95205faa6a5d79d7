//! The AGT action grammar: one grammar representation generated from the token registry,
//! rendered as XGrammar EBNF (vLLM, SGLang), llama.cpp GBNF and Lark (llguidance, the `lark`
//! package), and an in-Rust acceptance check over the same representation.
//!
//! An AGT block is `<AGT>` action+ `</AGT>`, tokens concatenated without separators:
//!
//! * `<MOVE>` BONE POS POS POS — BONE is `<FEMUR>` or `<TIBIA>`, POS a `position_mm` bin;
//! * `<ALIGN>` PLANE POS POS POS — PLANE one of the plane tokens;
//! * `<CUT>` PLANE DEPTH — DEPTH a `depth_mm` bin.
//!
//! Safety is part of the language: a CUT on plane P is allowed only directly after an ALIGN
//! on P or after a CUT on P; a MOVE ends the alignment; an ALIGN on Q switches it to Q. The
//! state at the start of a block depends on the action before it, hence one start rule per
//! [`StartState`]: `root` (nothing aligned) and `root_aligned_<plane_id>`.
//!
//! Bin tokens are matched by range-restricted digit patterns derived from each quantizer's
//! bin count (`0[0-9][0-9][0-9] | 10[0-1][0-9] | 102[0-3]` for 1024 bins), so an
//! out-of-range token such as `<POS_1024>` is rejected.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::error::{Error, IoContext as _, Result};
use crate::ingest::case::PLANE_IDS;
use crate::tokenize::registry::{self, Quantizer};

/// One element of a sequence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Elem {
    /// A literal string (never empty).
    Lit(String),
    /// One byte in any of the inclusive ranges (ASCII only).
    Class(Vec<(u8, u8)>),
    /// A reference to the rule of that name.
    Ref(String),
}

/// One rule: alternatives of sequences.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rule {
    /// Rule name: lowercase ASCII letters, digits and `_`.
    pub name: String,
    /// A lexical rule spells (part of) one token and refers to lexical rules only; Lark
    /// renders it as a terminal.
    pub lexical: bool,
    /// How a rejection message names what this rule matches (lexical token rules).
    pub label: Option<String>,
    /// The alternatives; each is a sequence of elements.
    pub alts: Vec<Vec<Elem>>,
}

/// A grammar: rules in rendering order, the start rules first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grammar {
    /// The rules.
    pub rules: Vec<Rule>,
}

/// Where a block starts: the alignment active after the action before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum StartState {
    /// No plane aligned (start of a case, or after a MOVE): start rule `root`.
    Free,
    /// The blade is aligned on this plane (one of [`PLANE_IDS`]): start rule
    /// `root_aligned_<plane_id>`.
    Aligned(&'static str),
}

impl StartState {
    /// Every start state: [`StartState::Free`], then one per plane in [`PLANE_IDS`] order.
    pub fn all() -> Vec<StartState> {
        std::iter::once(StartState::Free)
            .chain(PLANE_IDS.iter().map(|&p| StartState::Aligned(p)))
            .collect()
    }

    /// The aligned state of `plane_id`, if it is one of [`PLANE_IDS`].
    pub fn aligned(plane_id: &str) -> Option<StartState> {
        PLANE_IDS
            .iter()
            .find(|p| **p == plane_id)
            .map(|&p| StartState::Aligned(p))
    }

    /// The start rule's name: `root` or `root_aligned_<plane_id>` (EBNF and Lark spelling;
    /// GBNF writes `-` for `_`).
    pub fn rule_name(&self) -> String {
        match self {
            StartState::Free => "root".to_string(),
            StartState::Aligned(p) => format!("root_aligned_{p}"),
        }
    }

    /// The state a start rule names; accepts the GBNF spelling (`root-aligned-distal-femur`)
    /// too.
    pub fn from_rule_name(name: &str) -> Option<StartState> {
        let name = name.replace('-', "_");
        if name == "root" {
            return Some(StartState::Free);
        }
        StartState::aligned(name.strip_prefix("root_aligned_")?)
    }
}

impl std::str::FromStr for StartState {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        StartState::from_rule_name(s).ok_or_else(|| {
            Error::Config(format!(
                "unknown start rule {s:?}; expected one of {}",
                StartState::all()
                    .iter()
                    .map(StartState::rule_name)
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })
    }
}

impl std::fmt::Display for StartState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.rule_name())
    }
}

/// Why a text is not a valid AGT block from its start state.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "AGT text invalid at byte {offset}: found {found:?}, expected {}",
    .expected.join(" or ")
)]
pub struct GrammarReject {
    /// Byte offset of the token where the text stops being a valid prefix (the start of the
    /// token holding the first impossible byte; the start of the unfinished token, or the
    /// text's length, when the text is a valid prefix that ends too early).
    pub offset: usize,
    /// Byte offset of the first impossible byte (the text's length when it ends too early).
    pub byte: usize,
    /// The offending token as written (up to its `>`; empty at the end of the text).
    pub found: String,
    /// What the grammar allows at `offset`, sorted: tokens, bin ranges such as
    /// `<POS_0000>…<POS_1023>`, or `end of text`.
    pub expected: Vec<String>,
}

/// The three rendered syntaxes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Syntax {
    /// XGrammar EBNF (vLLM, SGLang): `name ::= ...`, `#` comments.
    Ebnf,
    /// llama.cpp GBNF: dashed rule names, start rule `root`.
    Gbnf,
    /// Lark (the `lark` package, llguidance): rules lowercase, terminals uppercase.
    Lark,
}

impl Syntax {
    fn extension(self) -> &'static str {
        match self {
            Syntax::Ebnf => "ebnf",
            Syntax::Gbnf => "gbnf",
            Syntax::Lark => "lark",
        }
    }
}

fn lit(s: &str) -> Elem {
    Elem::Lit(s.to_string())
}

fn r(name: &str) -> Elem {
    Elem::Ref(name.to_string())
}

fn rule(name: &str, alts: Vec<Vec<Elem>>) -> Rule {
    Rule {
        name: name.to_string(),
        lexical: false,
        label: None,
        alts,
    }
}

/// Appends `e` to `seq`, merging adjacent literals and writing a one-byte class as a literal.
fn push(seq: &mut Vec<Elem>, e: Elem) {
    let e = match e {
        Elem::Class(c) if c.len() == 1 && c[0].0 == c[0].1 => {
            Elem::Lit(char::from(c[0].0).to_string())
        }
        Elem::Lit(s) if s.is_empty() => return,
        e => e,
    };
    if let (Some(Elem::Lit(a)), Elem::Lit(b)) = (seq.last_mut(), &e) {
        a.push_str(b);
        return;
    }
    seq.push(e);
}

/// The digit strings `0…hi`, zero-padded to the width of `hi`, as alternatives of literal
/// prefixes and digit classes; `hi` must be ASCII digits (else no alternatives).
fn digit_range(hi: &str) -> Vec<Vec<Elem>> {
    let d = hi.as_bytes();
    if d.is_empty() || !d.iter().all(u8::is_ascii_digit) {
        return Vec::new();
    }
    let w = d.len();
    let mut alts = Vec::new();
    for i in 0..w {
        let rest = w - 1 - i;
        let all_nines = d[i + 1..].iter().all(|&c| c == b'9');
        let top = if all_nines {
            d[i]
        } else if d[i] > b'0' {
            d[i] - 1
        } else {
            continue;
        };
        let mut seq = Vec::new();
        push(&mut seq, Elem::Lit(hi[..i].to_string()));
        push(&mut seq, Elem::Class(vec![(b'0', top)]));
        for _ in 0..rest {
            push(&mut seq, Elem::Class(vec![(b'0', b'9')]));
        }
        alts.push(seq);
        if all_nines {
            break;
        }
    }
    alts
}

/// The two lexical rules of a quantizer's bin tokens: `<name> ::= "<PREFIX_" <name>_digits ">"`
/// and the range-restricted digits.
fn bin_rules(name: &str, q: &Quantizer) -> Result<[Rule; 2]> {
    let last = q
        .bins
        .checked_sub(1)
        .map(|b| q.token(b))
        .ok_or_else(|| Error::Config(format!("quantizer {} has no bins", q.name)))?;
    let open = format!("<{}_", q.prefix);
    let hi = last
        .strip_prefix(&open)
        .and_then(|s| s.strip_suffix('>'))
        .ok_or_else(|| Error::Config(format!("unexpected token shape {last}")))?;
    let digits = format!("{name}_digits");
    Ok([
        Rule {
            name: name.to_string(),
            lexical: true,
            label: Some(format!("{}…{last}", q.token(0))),
            alts: vec![vec![Elem::Lit(open), r(&digits), lit(">")]],
        },
        Rule {
            name: digits,
            lexical: true,
            label: None,
            alts: digit_range(hi),
        },
    ])
}

fn quantizer(name: &str) -> Result<&'static Quantizer> {
    registry::quantizer(name)
        .ok_or_else(|| Error::Config(format!("the token registry has no field {name}")))
}

impl Grammar {
    /// The AGT grammar generated from the token registry.
    pub fn agt() -> Result<Grammar> {
        let planes: Vec<(&str, String)> = PLANE_IDS
            .iter()
            .copied()
            .zip(registry::plane_tokens())
            .collect();
        let body = |s: StartState| match s {
            StartState::Free => "actions_free".to_string(),
            StartState::Aligned(p) => format!("actions_{p}"),
        };
        let then = |s: StartState| match s {
            StartState::Free => "then_free".to_string(),
            StartState::Aligned(p) => format!("then_{p}"),
        };
        let mut rules = Vec::new();
        for s in StartState::all() {
            rules.push(rule(&s.rule_name(), vec![vec![lit("<AGT>"), r(&body(s))]]));
        }
        for s in StartState::all() {
            let mut alts = vec![vec![r("move"), r(&then(StartState::Free))]];
            for &(p, _) in &planes {
                let q = StartState::Aligned(p);
                alts.push(vec![r(&format!("align_{p}")), r(&then(q))]);
            }
            if let StartState::Aligned(p) = s {
                alts.push(vec![r(&format!("cut_{p}")), r(&then(s))]);
            }
            rules.push(rule(&body(s), alts));
            rules.push(rule(&then(s), vec![vec![lit("</AGT>")], vec![r(&body(s))]]));
        }
        rules.push(rule("move", vec![vec![lit("<MOVE>"), r("bone"), r("xyz")]]));
        rules.push(rule(
            "bone",
            vec![vec![lit("<FEMUR>")], vec![lit("<TIBIA>")]],
        ));
        for (p, tok) in &planes {
            rules.push(rule(
                &format!("align_{p}"),
                vec![vec![lit("<ALIGN>"), lit(tok), r("xyz")]],
            ));
        }
        for (p, tok) in &planes {
            rules.push(rule(
                &format!("cut_{p}"),
                vec![vec![lit("<CUT>"), lit(tok), r("depth")]],
            ));
        }
        rules.push(rule("xyz", vec![vec![r("pos"), r("pos"), r("pos")]]));
        rules.extend(bin_rules("pos", quantizer("position_mm")?)?);
        rules.extend(bin_rules("depth", quantizer("depth_mm")?)?);
        Ok(Grammar { rules })
    }

    fn index(&self) -> BTreeMap<&str, usize> {
        self.rules
            .iter()
            .enumerate()
            .map(|(i, r)| (r.name.as_str(), i))
            .collect()
    }

    /// The rules reachable from `start`, in rendering order.
    fn reachable(&self, start: &str) -> Vec<&Rule> {
        let index = self.index();
        let mut seen = BTreeSet::new();
        let mut todo = vec![start];
        while let Some(n) = todo.pop() {
            if !seen.insert(n) {
                continue;
            }
            if let Some(&i) = index.get(n) {
                for alt in &self.rules[i].alts {
                    for e in alt {
                        if let Elem::Ref(m) = e {
                            todo.push(m.as_str());
                        }
                    }
                }
            }
        }
        self.rules
            .iter()
            .filter(|r| seen.contains(r.name.as_str()))
            .collect()
    }

    /// The grammar as text in `syntax`. With `start = None` the whole grammar, whose start
    /// rule is `root` (EBNF, GBNF) or `start: root` (Lark), every aligned start rule
    /// included; with a start state, the rules reachable from its start rule under a
    /// `root` (EBNF, GBNF) or `start` (Lark) alias, for engines that always start at `root`
    /// (`Some(StartState::Free)` renders as `None`).
    pub fn render(&self, syntax: Syntax, start: Option<StartState>) -> String {
        let doc = registry::registry_doc();
        let comment = if syntax == Syntax::Lark { "//" } else { "#" };
        let name = |n: &str, lexical: bool| match syntax {
            Syntax::Ebnf => n.to_string(),
            Syntax::Gbnf => n.replace('_', "-"),
            Syntax::Lark if lexical => n.to_ascii_uppercase(),
            Syntax::Lark => n.to_string(),
        };
        let lexical: BTreeSet<&str> = self
            .rules
            .iter()
            .filter(|r| r.lexical)
            .map(|r| r.name.as_str())
            .collect();
        let what = match syntax {
            Syntax::Ebnf => "XGrammar EBNF (vLLM, SGLang)",
            Syntax::Gbnf => "llama.cpp GBNF",
            Syntax::Lark => "Lark (lark, llguidance)",
        };
        let mut out = String::new();
        let _ = writeln!(out, "{comment} arthrocut AGT action grammar, {what}.");
        let _ = writeln!(
            out,
            "{comment} Token registry v{}, hash {}.",
            doc.version, doc.hash
        );
        let _ = writeln!(
            out,
            "{comment} Generated by `arthrocut grammar`; do not edit (see docs/tokens.md)."
        );
        // `root` is the free start already.
        let start_rule = start
            .filter(|s| *s != StartState::Free)
            .map(|s| s.rule_name());
        let rules: Vec<&Rule> = match &start_rule {
            None => self.rules.iter().collect(),
            Some(s) => self.reachable(s),
        };
        match (&start_rule, syntax) {
            (None, Syntax::Lark) => {
                let _ = writeln!(
                    out,
                    "{comment} Start rules: root (nothing aligned) and root_aligned_<plane_id>; \
                     `start` is root."
                );
                out.push_str("\nstart: root\n");
            }
            (None, _) => {
                let _ = writeln!(
                    out,
                    "{comment} Start rules: {} (nothing aligned) and {} for a block that starts \
                     aligned on <plane_id>.",
                    name("root", false),
                    name("root_aligned_<plane_id>", false)
                );
                out.push('\n');
            }
            (Some(s), _) => {
                let _ = writeln!(
                    out,
                    "{comment} Start state: {s} (the block starts with this plane aligned)."
                );
                let head = if syntax == Syntax::Lark {
                    "start:"
                } else {
                    "root ::="
                };
                let _ = writeln!(out, "\n{head} {}", name(s, false));
            }
        }
        for rl in rules {
            let alts: Vec<String> = rl
                .alts
                .iter()
                .map(|alt| {
                    alt.iter()
                        .map(|e| match e {
                            Elem::Lit(s) => quote(s),
                            Elem::Class(c) if syntax == Syntax::Lark => {
                                format!("/{}/", class(c))
                            }
                            Elem::Class(c) => class(c),
                            Elem::Ref(n) => name(n, lexical.contains(n.as_str())),
                        })
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .collect();
            let n = name(&rl.name, rl.lexical);
            match syntax {
                Syntax::Lark => {
                    let _ = writeln!(out, "{n}: {}", alts.join("\n    | "));
                }
                _ => {
                    let _ = writeln!(out, "{n} ::= {}", alts.join(" | "));
                }
            }
        }
        out
    }
}

fn quote(s: &str) -> String {
    let mut q = String::from("\"");
    for c in s.chars() {
        if c == '"' || c == '\\' {
            q.push('\\');
        }
        q.push(c);
    }
    q.push('"');
    q
}

fn class(c: &[(u8, u8)]) -> String {
    let esc = |b: u8| {
        let ch = char::from(b);
        if matches!(ch, ']' | '\\' | '-' | '^' | '[' | '/') {
            format!("\\{ch}")
        } else {
            ch.to_string()
        }
    };
    let mut s = String::from("[");
    for &(lo, hi) in c {
        s.push_str(&esc(lo));
        if hi != lo {
            s.push('-');
            s.push_str(&esc(hi));
        }
    }
    s.push(']');
    s
}

/// The registry's AGT grammar, built once.
fn agt() -> &'static std::result::Result<Grammar, String> {
    static G: OnceLock<std::result::Result<Grammar, String>> = OnceLock::new();
    G.get_or_init(|| Grammar::agt().map_err(|e| e.to_string()))
}

/// Writes `agt.ebnf`, `agt.gbnf`, `agt.lark` (every start rule) and, per plane,
/// `agt-aligned-<plane_id>.{ebnf,gbnf,lark}` (start rule renamed `root` / `start`) into
/// `dir` (created if missing), each through a temporary file and a rename. Returns the
/// paths in writing order; the bytes depend on the registry only.
pub fn write_grammars(dir: &Path) -> Result<Vec<PathBuf>> {
    let g = Grammar::agt()?;
    std::fs::create_dir_all(dir).at(dir)?;
    let syntaxes = [Syntax::Ebnf, Syntax::Gbnf, Syntax::Lark];
    let mut files: Vec<(String, String)> = syntaxes
        .iter()
        .map(|&s| (format!("agt.{}", s.extension()), g.render(s, None)))
        .collect();
    for p in PLANE_IDS {
        for &s in &syntaxes {
            files.push((
                format!("agt-aligned-{p}.{}", s.extension()),
                g.render(s, Some(StartState::Aligned(p))),
            ));
        }
    }
    let mut written = Vec::new();
    for (name, text) in files {
        let path = dir.join(&name);
        let tmp = dir.join(format!(".{name}.partial-{}", std::process::id()));
        std::fs::write(&tmp, text.as_bytes()).at(&tmp)?;
        std::fs::rename(&tmp, &path).at(&path)?;
        written.push(path);
    }
    Ok(written)
}

/// A position in the grammar: element `elem` of alternative `alt` of rule `rule`, byte `off`
/// into it when it is a literal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Pos {
    rule: usize,
    alt: usize,
    elem: usize,
    off: usize,
}

/// Parse stacks: the top is the current terminal position, the rest what follows it.
type Stacks = BTreeSet<Vec<Pos>>;

struct Matcher<'g> {
    g: &'g Grammar,
    index: BTreeMap<&'g str, usize>,
}

impl<'g> Matcher<'g> {
    fn elem(&self, p: Pos) -> Option<&'g Elem> {
        self.g.rules.get(p.rule)?.alts.get(p.alt)?.get(p.elem)
    }

    /// Adds to `out` every stack reachable from `stack` by expanding rule references and
    /// finishing sequences until its top is a terminal (or it is empty: the text may end).
    fn expand(&self, mut stack: Vec<Pos>, out: &mut Stacks, depth: usize) {
        if depth > 256 {
            return; // only a left-recursive grammar gets here; ours has none
        }
        let Some(&top) = stack.last() else {
            out.insert(stack);
            return;
        };
        match self.elem(top) {
            None => {
                stack.pop();
                self.expand(stack, out, depth + 1);
            }
            Some(Elem::Lit(_) | Elem::Class(_)) => {
                out.insert(stack);
            }
            Some(Elem::Ref(n)) => {
                let Some(&ri) = self.index.get(n.as_str()) else {
                    return;
                };
                stack.pop();
                let next = Pos {
                    elem: top.elem + 1,
                    off: 0,
                    ..top
                };
                if self.elem(next).is_some() {
                    stack.push(next);
                }
                for alt in 0..self.g.rules[ri].alts.len() {
                    let mut s = stack.clone();
                    s.push(Pos {
                        rule: ri,
                        alt,
                        elem: 0,
                        off: 0,
                    });
                    self.expand(s, out, depth + 1);
                }
            }
        }
    }

    fn start(&self, rule: &str) -> Stacks {
        let mut out = Stacks::new();
        if let Some(&ri) = self.index.get(rule) {
            for alt in 0..self.g.rules[ri].alts.len() {
                let s = vec![Pos {
                    rule: ri,
                    alt,
                    elem: 0,
                    off: 0,
                }];
                self.expand(s, &mut out, 0);
            }
        }
        out
    }

    fn step(&self, stacks: &Stacks, b: u8) -> Stacks {
        let mut out = Stacks::new();
        for s in stacks {
            let Some(&top) = s.last() else { continue };
            let next = match self.elem(top) {
                Some(Elem::Lit(l)) if l.as_bytes().get(top.off) == Some(&b) => {
                    if top.off + 1 < l.len() {
                        Pos {
                            off: top.off + 1,
                            ..top
                        }
                    } else {
                        Pos {
                            elem: top.elem + 1,
                            off: 0,
                            ..top
                        }
                    }
                }
                Some(Elem::Class(c)) if c.iter().any(|&(lo, hi)| lo <= b && b <= hi) => Pos {
                    elem: top.elem + 1,
                    off: 0,
                    ..top
                },
                _ => continue,
            };
            let mut s = s.clone();
            if let Some(t) = s.last_mut() {
                *t = next;
            }
            self.expand(s, &mut out, 0);
        }
        out
    }

    /// What the stacks at a token start allow, for a rejection message.
    fn expected(&self, stacks: &Stacks) -> Vec<String> {
        let mut set = BTreeSet::new();
        for s in stacks {
            let Some(&top) = s.last() else {
                set.insert("end of text".to_string());
                continue;
            };
            let rule = &self.g.rules[top.rule];
            if let Some(label) = rule.label.as_ref().filter(|_| rule.lexical) {
                set.insert(label.clone());
                continue;
            }
            match self.elem(top) {
                Some(Elem::Lit(l)) => {
                    // A literal may hold several tokens; name the first.
                    let rest = &l[top.off.min(l.len())..];
                    let end = rest.find('>').map_or(rest.len(), |i| i + 1);
                    set.insert(rest[..end].to_string());
                }
                Some(Elem::Class(c)) => {
                    set.insert(class(c));
                }
                _ => {}
            }
        }
        set.into_iter().collect()
    }
}

/// The token starting at `offset` as written: up to and including its `>` (at most 48
/// bytes, cut at a character boundary).
fn token_at(text: &str, offset: usize) -> String {
    let rest = text.get(offset..).unwrap_or("");
    let mut end = 0;
    for (i, c) in rest.char_indices() {
        if i >= 48 {
            break;
        }
        end = i + c.len_utf8();
        if c == '>' {
            break;
        }
    }
    rest[..end].to_string()
}

/// Whether `text` is one complete AGT block from `start`; otherwise where it stops being a
/// valid prefix and what the grammar allows there.
pub fn accepts(start: StartState, text: &str) -> std::result::Result<(), GrammarReject> {
    let g = match agt() {
        Ok(g) => g,
        Err(e) => {
            return Err(GrammarReject {
                offset: 0,
                byte: 0,
                found: token_at(text, 0),
                expected: vec![format!("a buildable grammar ({e})")],
            });
        }
    };
    let m = Matcher {
        g,
        index: g.index(),
    };
    let mut cur = m.start(&start.rule_name());
    let mut tok_start = 0;
    let mut at_tok_start = cur.clone();
    for (i, &b) in text.as_bytes().iter().enumerate() {
        if b == b'<' && i != tok_start {
            tok_start = i;
            at_tok_start = cur.clone();
        }
        let next = m.step(&cur, b);
        if next.is_empty() {
            return Err(GrammarReject {
                offset: tok_start,
                byte: i,
                found: token_at(text, tok_start),
                expected: m.expected(&at_tok_start),
            });
        }
        cur = next;
        if b == b'>' {
            tok_start = i + 1;
            at_tok_start = cur.clone();
        }
    }
    if cur.iter().any(Vec::is_empty) {
        return Ok(());
    }
    Err(GrammarReject {
        offset: tok_start,
        byte: text.len(),
        found: token_at(text, tok_start),
        expected: m.expected(&at_tok_start),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pos(b: u32) -> String {
        registry::quantizer("position_mm").unwrap().token(b)
    }

    fn depth(b: u32) -> String {
        registry::quantizer("depth_mm").unwrap().token(b)
    }

    fn xyz() -> String {
        format!("{}{}{}", pos(0), pos(512), pos(1023))
    }

    fn mv() -> String {
        format!("<MOVE><FEMUR>{}", xyz())
    }

    fn align(p: &str) -> String {
        format!("<ALIGN><PLANE_{p}>{}", xyz())
    }

    fn cut(p: &str) -> String {
        format!("<CUT><PLANE_{p}>{}", depth(437))
    }

    fn block(actions: &[String]) -> String {
        format!("<AGT>{}</AGT>", actions.concat())
    }

    /// Matches a sequence of literals and classes (no references) against all of `s`.
    fn seq_matches(seq: &[Elem], s: &[u8]) -> bool {
        let mut i = 0;
        for e in seq {
            match e {
                Elem::Lit(l) => {
                    if !s[i..].starts_with(l.as_bytes()) {
                        return false;
                    }
                    i += l.len();
                }
                Elem::Class(c) => {
                    let Some(&b) = s.get(i) else { return false };
                    if !c.iter().any(|&(lo, hi)| lo <= b && b <= hi) {
                        return false;
                    }
                    i += 1;
                }
                Elem::Ref(_) => return false,
            }
        }
        i == s.len()
    }

    #[test]
    fn the_digit_range_matches_exactly_the_bins_for_any_bin_count() {
        let base = *registry::quantizer("position_mm").unwrap();
        for bins in [
            1, 2, 7, 9, 10, 11, 99, 100, 101, 256, 512, 999, 1000, 1001, 1024, 4096, 10_000, 10_001,
        ] {
            let q = Quantizer { bins, ..base };
            let [tok, digits] = bin_rules("pos", &q).unwrap();
            assert_eq!(
                tok.label.as_deref(),
                Some(&*format!("{}…{}", q.token(0), q.token(bins - 1)))
            );
            let width = q.token(bins - 1).len() - "<POS_>".len();
            let alts = &digits.alts;
            // At most one alternative per digit position.
            assert!(alts.len() <= width, "{bins}: {alts:?}");
            for n in 0..10u32.pow(width as u32) {
                let s = format!("{n:0width$}");
                let hits = alts.iter().filter(|a| seq_matches(a, s.as_bytes())).count();
                assert_eq!(hits > 0, n < bins, "bins {bins}, {s}: {alts:?}");
                assert!(hits <= 1, "bins {bins}, {s}: alternatives overlap");
            }
        }
        let q = Quantizer { bins: 0, ..base };
        assert!(bin_rules("pos", &q).is_err());
        let q1024 = bin_rules("pos", &base).unwrap();
        assert_eq!(
            Grammar {
                rules: q1024.to_vec()
            }
            .render(Syntax::Ebnf, None)
            .lines()
            .last(),
            Some(r#"pos_digits ::= "0" [0-9] [0-9] [0-9] | "10" [0-1] [0-9] | "102" [0-3]"#)
        );
    }

    #[test]
    fn every_action_is_accepted_from_the_right_start_states() {
        for s in StartState::all() {
            assert_eq!(accepts(s, &block(&[mv()])), Ok(()), "{s}");
            assert_eq!(
                accepts(s, &format!("<AGT><MOVE><TIBIA>{}</AGT>", xyz())),
                Ok(())
            );
            for p in PLANE_IDS {
                assert_eq!(accepts(s, &block(&[align(p)])), Ok(()), "{s} {p}");
                assert_eq!(
                    accepts(s, &block(&[align(p), cut(p), cut(p)])),
                    Ok(()),
                    "{s} {p}"
                );
                let want = s == StartState::Aligned(p);
                assert_eq!(accepts(s, &block(&[cut(p)])).is_ok(), want, "{s} {p}");
            }
        }
        // Extreme bins.
        let t = format!(
            "<AGT><ALIGN><PLANE_tibial>{}{}{}<CUT><PLANE_tibial>{}<CUT><PLANE_tibial>{}</AGT>",
            pos(0),
            pos(1023),
            pos(0),
            depth(0),
            depth(1023)
        );
        assert_eq!(accepts(StartState::Free, &t), Ok(()));
        // ALIGN on Q switches the alignment; MOVE then ALIGN re-aligns.
        let t = block(&[
            align("distal_femur"),
            align("tibial"),
            cut("tibial"),
            mv(),
            align("distal_femur"),
            cut("distal_femur"),
        ]);
        assert_eq!(accepts(StartState::Free, &t), Ok(()));
    }

    #[test]
    fn unsafe_or_malformed_blocks_are_rejected_at_the_offending_token() {
        let free = StartState::Free;
        // CUT before any ALIGN.
        let e = accepts(free, &block(&[cut("tibial")])).unwrap_err();
        assert_eq!((e.offset, e.byte), (5, 6));
        assert_eq!(e.found, "<CUT>");
        assert_eq!(e.expected, ["<ALIGN>", "<MOVE>"]);
        assert!(e.to_string().contains("byte 5"), "{e}");
        // CUT on P after ALIGN on Q: the plane token is the offence.
        let t = block(&[align("distal_femur"), cut("tibial")]);
        let e = accepts(free, &t).unwrap_err();
        let at = "<AGT>".len() + align("distal_femur").len() + "<CUT>".len();
        assert_eq!(e.offset, at);
        assert_eq!(e.found, "<PLANE_tibial>");
        assert_eq!(e.expected, ["<PLANE_distal_femur>"]);
        // From an aligned start, CUT on another plane.
        let e = accepts(
            StartState::Aligned("tibial"),
            &block(&[cut("distal_femur")]),
        );
        assert_eq!(e.unwrap_err().offset, "<AGT><CUT>".len());
        // MOVE then CUT.
        let t = block(&[align("tibial"), mv(), cut("tibial")]);
        let e = accepts(free, &t).unwrap_err();
        assert_eq!(e.offset, t.find("<CUT>").unwrap());
        assert_eq!(e.expected, ["</AGT>", "<ALIGN>", "<MOVE>"]);
        // Out-of-range bins.
        for bad in ["<POS_1024>", "<POS_9999>", "<POS_512>", "<POS_-001>"] {
            let t = format!("<AGT><MOVE><FEMUR>{bad}{}{}</AGT>", pos(1), pos(2));
            let e = accepts(free, &t).unwrap_err();
            assert_eq!(e.offset, 18, "{bad}");
            assert_eq!(e.found, bad);
            assert_eq!(e.expected, ["<POS_0000>…<POS_1023>"]);
        }
        let t = format!(
            "<AGT>{}<CUT><PLANE_tibial><DEPTH_1024></AGT>",
            align("tibial")
        );
        let e = accepts(free, &t).unwrap_err();
        assert_eq!(e.found, "<DEPTH_1024>");
        assert_eq!(e.expected, ["<DEPTH_0000>…<DEPTH_1023>"]);
        // Unknown plane.
        let t = format!("<AGT><ALIGN><PLANE_patella>{}</AGT>", xyz());
        let e = accepts(free, &t).unwrap_err();
        assert_eq!((e.offset, e.found.as_str()), (12, "<PLANE_patella>"));
        assert_eq!(e.expected.len(), 6);
        // Empty block, unfinished block, trailing text, separators, foreign tokens.
        let e = accepts(free, "<AGT></AGT>").unwrap_err();
        assert_eq!((e.offset, e.found.as_str()), (5, "</AGT>"));
        let e = accepts(free, "<AGT>").unwrap_err();
        assert_eq!((e.offset, e.byte, e.found.as_str()), (5, 5, ""));
        let e = accepts(free, &format!("<AGT>{}", mv())).unwrap_err();
        assert_eq!(e.expected, ["</AGT>", "<ALIGN>", "<MOVE>"]);
        let e = accepts(free, "<AGT><MO").unwrap_err();
        assert_eq!((e.offset, e.byte, e.found.as_str()), (5, 8, "<MO"));
        let e = accepts(free, &format!("{}x", block(&[mv()]))).unwrap_err();
        assert_eq!(e.expected, ["end of text"]);
        assert_eq!(e.found, "x");
        let e = accepts(free, &format!("<AGT> {}</AGT>", mv())).unwrap_err();
        assert_eq!((e.offset, e.byte), (5, 5));
        let e = accepts(free, "").unwrap_err();
        assert_eq!(e.expected, ["<AGT>"]);
        let t = format!("<AGT><MOVE><FEMUR><TILT_0000>{}{}</AGT>", pos(0), pos(0));
        assert_eq!(accepts(free, &t).unwrap_err().offset, 18);
        let t = format!("<AGT><MOVE><PATELLA>{}</AGT>", xyz());
        assert_eq!(
            accepts(free, &t).unwrap_err().expected,
            ["<FEMUR>", "<TIBIA>"]
        );
        assert!(accepts(free, "<AGT><MOVE>\u{e9}</AGT>").is_err());
    }

    #[test]
    fn start_states_round_trip_through_their_rule_names() {
        let all = StartState::all();
        assert_eq!(all.len(), 1 + PLANE_IDS.len());
        for s in &all {
            assert_eq!(StartState::from_rule_name(&s.rule_name()), Some(*s));
            assert_eq!(
                StartState::from_rule_name(&s.rule_name().replace('_', "-")),
                Some(*s)
            );
            assert_eq!(s.rule_name().parse::<StartState>().unwrap(), *s);
        }
        assert_eq!(
            StartState::from_rule_name("root_aligned_distal_femur"),
            Some(StartState::Aligned("distal_femur"))
        );
        for bad in [
            "",
            "start",
            "root_aligned_",
            "root_aligned_patella",
            "rootx",
        ] {
            assert_eq!(StartState::from_rule_name(bad), None, "{bad}");
            assert!(bad.parse::<StartState>().is_err());
        }
    }

    #[test]
    fn every_rendering_is_closed_and_names_are_legal_in_its_syntax() {
        let g = Grammar::agt().unwrap();
        let hash = registry::registry_doc().hash;
        for syntax in [Syntax::Ebnf, Syntax::Gbnf, Syntax::Lark] {
            for start in std::iter::once(None).chain(StartState::all().into_iter().map(Some)) {
                let text = g.render(syntax, start);
                assert!(text.contains(&hash));
                assert_eq!(text, g.render(syntax, start), "deterministic");
                let sep = if syntax == Syntax::Lark { ":" } else { " ::=" };
                let mut defined = BTreeSet::new();
                let mut used = BTreeSet::new();
                for line in text.lines().filter(|l| !l.starts_with(['#', '/'])) {
                    let line = line.trim_start_matches("    | ");
                    let body = match line.split_once(sep) {
                        Some((name, body)) if !name.contains(' ') && !name.is_empty() => {
                            assert!(defined.insert(name.to_string()), "{name} twice");
                            let ok = match syntax {
                                Syntax::Ebnf => name.bytes().all(|c| {
                                    c.is_ascii_lowercase() || c.is_ascii_digit() || c == b'_'
                                }),
                                Syntax::Gbnf => name.bytes().all(|c| {
                                    c.is_ascii_lowercase() || c.is_ascii_digit() || c == b'-'
                                }),
                                Syntax::Lark => {
                                    name.bytes().all(|c| c.is_ascii_alphanumeric() || c == b'_')
                                }
                            };
                            assert!(ok, "{syntax:?}: rule name {name}");
                            body
                        }
                        _ => line,
                    };
                    for word in body.split_whitespace() {
                        if !word.starts_with(['"', '[', '/', '|']) {
                            used.insert(word.to_string());
                        }
                    }
                }
                for u in &used {
                    assert!(defined.contains(u), "{syntax:?} {start:?}: {u} undefined");
                }
                let root = if syntax == Syntax::Lark {
                    "start"
                } else {
                    "root"
                };
                assert!(defined.contains(root));
            }
        }
        // Lexical rules refer to lexical rules only (Lark terminals cannot use rules).
        let lexical: BTreeSet<&str> = g
            .rules
            .iter()
            .filter(|r| r.lexical)
            .map(|r| r.name.as_str())
            .collect();
        for rl in g.rules.iter().filter(|r| r.lexical) {
            for e in rl.alts.iter().flatten() {
                if let Elem::Ref(n) = e {
                    assert!(lexical.contains(n.as_str()), "{} → {n}", rl.name);
                }
            }
        }
    }

    #[test]
    fn write_grammars_writes_deterministic_files() {
        let dir = tempfile::tempdir().unwrap();
        let a = write_grammars(dir.path()).unwrap();
        assert_eq!(a.len(), 3 + 3 * PLANE_IDS.len());
        let bytes: Vec<Vec<u8>> = a.iter().map(|p| std::fs::read(p).unwrap()).collect();
        let b = write_grammars(dir.path()).unwrap();
        assert_eq!(a, b);
        for (p, want) in b.iter().zip(&bytes) {
            assert_eq!(&std::fs::read(p).unwrap(), want);
        }
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(names.iter().all(|n| !n.starts_with('.')), "{names:?}");
        assert!(a[1].ends_with("agt.gbnf"));
    }
}
