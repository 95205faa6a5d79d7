//! The corpus of inputs that must fail cleanly: each entry breaks one file of a copy of the
//! fixture case in one way, runs `arthrocut inspect` on it and requires a non-zero exit, no
//! panic, and a message naming the file, the record and what is wrong.

mod common;

use std::fs;
use std::path::Path;

use common::*;

/// One malformed input: what to break and what the message must say.
struct Entry {
    name: &'static str,
    /// Breaks the case copy in place.
    apply: fn(&Path),
    /// Every one of these must appear in stderr (the file, the record, the fault).
    expect: &'static [&'static str],
}

fn lines(path: &Path) -> Vec<String> {
    fs::read_to_string(path)
        .unwrap()
        .split_inclusive('\n')
        .map(str::to_string)
        .collect()
}

fn write_lines(path: &Path, lines: &[String]) {
    fs::write(path, lines.concat()).unwrap();
}

/// Rewrites line `n` (1-based) of `rel` with `f`.
fn edit_line(case: &Path, rel: &str, n: usize, f: impl Fn(&str) -> String) {
    let p = case.join(rel);
    let mut l = lines(&p);
    l[n - 1] = f(&l[n - 1]);
    write_lines(&p, &l);
}

/// Replaces the `k`-th (0-based) comma-separated cell of an NDI line.
fn ndi_cell(line: &str, k: usize, value: &str) -> String {
    let (body, eol) = line.split_at(line.trim_end_matches(['\r', '\n']).len());
    let mut cells: Vec<&str> = body.split(',').collect();
    cells[k] = value;
    format!("{}{eol}", cells.join(","))
}

const NDI: &str = "tracking/ndi_track.csv";
const RTDE: &str = "robot/rtde.csv";
// Columns of the first NDI tool block: 0 count, 1 Port, 2 Frame, 3 Time, 4 Face, 5 State,
// 6..9 Q0..Qz, 10..12 Tx..Tz.
const NDI_STATE: usize = 5;
const NDI_TX: usize = 10;

fn first_ok_line(case: &Path) -> usize {
    lines(&case.join(NDI))
        .iter()
        .position(|l| l.split(',').nth(NDI_STATE) == Some("OK"))
        .unwrap()
        + 1
}

fn corpus() -> Vec<Entry> {
    vec![
        Entry {
            name: "NDI: last line truncated",
            apply: |c| {
                let p = c.join(NDI);
                let mut l = lines(&p);
                let last = l.pop().unwrap();
                l.push(last[..last.len() / 2].to_string());
                write_lines(&p, &l);
            },
            expect: &["ndi_track.csv:1837:", "truncated"],
        },
        Entry {
            name: "NDI: wrong column count",
            apply: |c| edit_line(c, NDI, 5, |l| l.replacen(",OK,", ",", 1)),
            expect: &[
                "ndi_track.csv:5:",
                "column count",
                "expected 91",
                "found 90",
            ],
        },
        Entry {
            name: "NDI: NaN pose in an OK row",
            apply: |c| {
                let n = first_ok_line(c) + 3;
                edit_line(c, NDI, n, |l| {
                    ndi_cell(&ndi_cell(l, NDI_STATE, "OK"), NDI_TX, "NaN")
                });
            },
            expect: &[
                "ndi_track.csv:5:",
                "SawArray-8700449",
                "missing or sentinel",
                "NaN",
            ],
        },
        Entry {
            name: "NDI: unknown state string",
            apply: |c| edit_line(c, NDI, 7, |l| ndi_cell(l, NDI_STATE, "Okay")),
            expect: &["ndi_track.csv:7:", "unknown State `Okay`"],
        },
        Entry {
            name: "NDI: non-monotonic time",
            apply: |c| {
                let p = c.join(NDI);
                let mut l = lines(&p);
                l.swap(9, 10);
                write_lines(&p, &l);
            },
            expect: &["ndi_track.csv:11:", "goes backwards"],
        },
        Entry {
            name: "NDI: non-unit quaternion in an OK row",
            apply: |c| {
                let n = first_ok_line(c) + 5;
                edit_line(c, NDI, n, |l| {
                    ndi_cell(&ndi_cell(l, NDI_STATE, "OK"), 6, "0.5")
                });
            },
            expect: &["ndi_track.csv:7:", "quaternion", "norm"],
        },
        Entry {
            name: "RTDE: last line truncated",
            apply: |c| {
                let p = c.join(RTDE);
                let mut l = lines(&p);
                let last = l.pop().unwrap();
                l.push(last[..last.len() / 3].to_string());
                write_lines(&p, &l);
            },
            expect: &["rtde.csv:3748:", "truncated"],
        },
        Entry {
            name: "RTDE: wrong column count",
            apply: |c| edit_line(c, RTDE, 4, |l| l.replacen(' ', "  x ", 1)),
            expect: &["rtde.csv:4:", "column count"],
        },
        Entry {
            name: "RTDE: non-monotonic timestamp",
            apply: |c| {
                let p = c.join(RTDE);
                let mut l = lines(&p);
                l.swap(20, 21);
                write_lines(&p, &l);
            },
            expect: &["rtde.csv:22:", "timestamp goes backwards"],
        },
        Entry {
            name: "RTDE: a number that is not one",
            apply: |c| {
                edit_line(c, RTDE, 9, |l| {
                    let mut cells: Vec<&str> = l.split(' ').collect();
                    cells[8] = "0.12.3e"; // actual_q_1
                    cells.join(" ")
                })
            },
            expect: &["rtde.csv:9:", "actual_q_1", "0.12.3e"],
        },
        Entry {
            name: "RGB-D: missing image file",
            apply: |c| fs::remove_file(c.join("rgbd/color").join(first_rgbd_name(c, 3))).unwrap(),
            expect: &["frames.csv:3:", "023473.png", "does not exist"],
        },
        Entry {
            name: "RGB-D: 8-bit depth PNG",
            apply: |c| {
                let name = first_rgbd_name(c, 2);
                let img = image::GrayImage::from_pixel(
                    rgbd_size(c).0,
                    rgbd_size(c).1,
                    image::Luma([7u8]),
                );
                img.save(c.join("rgbd/depth").join(name)).unwrap();
            },
            expect: &[
                "frames.csv:2:",
                "depth/023472.png",
                "8-bit",
                "must be 16-bit",
            ],
        },
        Entry {
            name: "MCAP: unknown schema on the joint-state topic",
            apply: |c| write_mcap_with_unknown_schema(&c.join("robot/robot.mcap")),
            expect: &["robot.mcap:", "topic /joint_states", "my_msgs/msg/Foo"],
        },
        Entry {
            name: "MCAP: truncated file",
            apply: |c| {
                let p = c.join("robot/robot.mcap");
                let b = fs::read(&p).unwrap();
                fs::write(&p, &b[..b.len() / 2]).unwrap();
            },
            expect: &["robot.mcap:", "truncated"],
        },
        Entry {
            name: "console: malformed JSON line",
            apply: |c| edit_line(c, "console/console.jsonl", 4, |l| l.replacen('}', "", 1)),
            expect: &["console.jsonl:4:", "not valid JSON"],
        },
        Entry {
            name: "console: command without its parameters",
            apply: |c| {
                let p = c.join("console/console.jsonl");
                let l = lines(&p);
                let n = l
                    .iter()
                    .position(|l| l.contains("\"type\":\"command\""))
                    .unwrap()
                    + 1;
                edit_line(c, "console/console.jsonl", n, |l| {
                    let a = l.find(",\"target_mm\":[").unwrap();
                    let b = a + l[a..].find(']').unwrap() + 1;
                    format!("{}{}", &l[..a], &l[b..])
                });
            },
            expect: &["console.jsonl:7:", "MOVE", "target_mm"],
        },
        Entry {
            name: "case.toml: names a file that is not there",
            apply: |c| fs::remove_file(c.join(RTDE)).unwrap(),
            expect: &["case.toml", "files.robot_csv", "does not exist"],
        },
    ]
}

/// Name of the colour/depth file on data line `n` (2-based: line 1 is the header).
fn first_rgbd_name(case: &Path, n: usize) -> String {
    let l = lines(&case.join("rgbd/frames.csv"));
    let color = l[n - 1].split(',').nth(3).unwrap();
    Path::new(color)
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned()
}

fn rgbd_size(case: &Path) -> (u32, u32) {
    let v: serde_json::Value =
        serde_json::from_slice(&fs::read(case.join("rgbd/intrinsics.json")).unwrap()).unwrap();
    let w = v["depth"]["width"].as_u64().unwrap();
    let h = v["depth"]["height"].as_u64().unwrap();
    (w as u32, h as u32)
}

fn write_mcap_with_unknown_schema(path: &Path) {
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(fs::File::create(path).unwrap())).unwrap();
    let schema = w
        .add_schema("my_msgs/msg/Foo", "ros2msg", b"float64 x")
        .unwrap();
    let ch = w
        .add_channel(schema, "/joint_states", "cdr", &Default::default())
        .unwrap();
    for k in 0..3u32 {
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: k,
            log_time: 1_000 + u64::from(k),
            publish_time: 1_000,
        };
        w.write_to_known_channel(&header, &[0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
            .unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn every_malformed_input_fails_cleanly_with_file_and_record() {
    let tmp = tempdir();
    let mut failures = Vec::new();
    for (k, entry) in corpus().iter().enumerate() {
        let case = tmp.path().join(format!("case{k:02}"));
        copy_dir(&fixture(), &case);
        (entry.apply)(&case);
        let r = arthrocut(&["inspect", case.to_str().unwrap()]);
        let msg = r.stderr.trim();
        let missing: Vec<&str> = entry
            .expect
            .iter()
            .copied()
            .filter(|s| !msg.contains(s))
            .collect();
        if r.ok || msg.contains("panicked") || !missing.is_empty() {
            failures.push(format!(
                "{}: ok={} missing {missing:?}\n    stderr: {msg}",
                entry.name, r.ok
            ));
        } else {
            eprintln!("{:<46} → {msg}", entry.name);
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} entries did not fail cleanly:\n{}",
        failures.len(),
        corpus().len(),
        failures.join("\n")
    );
}

#[test]
fn the_unbroken_copy_passes() {
    let tmp = tempdir();
    copy_dir(&fixture(), tmp.path());
    let r = arthrocut(&["inspect", tmp.path().to_str().unwrap()]);
    assert!(r.ok, "{}", r.stderr);
}
