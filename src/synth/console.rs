//! Writes the console log: phase events, motion commands (the action ground truth), sync
//! events shared with the tracker and the robot, and free-text notes.

use std::path::Path;

use serde_json::{Value, json};

use crate::error::{IoContext, Result};

/// One console event on the reference clock.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// Reference time, Unix ns.
    pub t_ns: i64,
    /// The event's JSON fields besides `t_ns` and `seq`.
    pub body: Value,
}

impl Event {
    /// An event of `kind` with extra fields.
    pub fn new(t_ns: i64, kind: &str, fields: Value) -> Self {
        let mut body = json!({ "type": kind });
        if let (Value::Object(b), Value::Object(f)) = (&mut body, fields) {
            b.extend(f);
        }
        Event { t_ns, body }
    }
}

/// Sorts events by time (stable, so same-time events keep their order), numbers them and
/// writes one JSON object per line.
pub fn write_console(path: &Path, mut events: Vec<Event>) -> Result<usize> {
    events.sort_by_key(|e| e.t_ns);
    let mut out = String::new();
    for (seq, e) in events.iter().enumerate() {
        let mut obj = serde_json::Map::new();
        obj.insert("t_ns".into(), json!(e.t_ns));
        obj.insert("seq".into(), json!(seq));
        if let Value::Object(b) = &e.body {
            for (k, v) in b {
                obj.insert(k.clone(), v.clone());
            }
        }
        out.push_str(&serde_json::to_string(&Value::Object(obj)).expect("JSON value serialises"));
        out.push('\n');
    }
    std::fs::write(path, out).at(path)?;
    Ok(events.len())
}
