#!/usr/bin/env python3
"""Independent-reader check of an arthrocut case folder.

Reads a case written by `arthrocut synth` with third-party Python readers (jsonschema,
pydicom, nibabel, mcap + mcap-ros2-support, rosbags, Pillow, the csv module) and checks
it against what the case itself declares and against `ground_truth/truth.json`. None of
this shares code with the Rust crate, so a bug in the writer and the Rust reader that
cancel out still shows up here.

    python tests/python/check_case.py CASE_DIR [--schemas DIR]

Every failed check is printed (not just the first); the exit code is 0 only when all
checks pass. The last line reads `check_case: N passed, M failed`.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
import time
import tomllib
import traceback
from pathlib import Path

import numpy as np

# Tolerances (mm unless noted).
TOL_AFFINE_MM = 1e-4  # DICOM (DS strings) vs truth affine.
# NIfTI-1 stores srow_*/quatern_*/pixdim as float32: coordinates of ~500 mm carry up to
# ~3e-5 mm of rounding; 1e-4 mm still holds for the profiles here.
TOL_NIFTI_MM = 1e-4
TOL_JOINT_RAD = 1e-6  # rtde.csv has 7 decimals.
TOL_TCP_MM = 1e-3  # rtde.csv TCP position has 7 decimals in m = 1e-4 mm.
TOL_QUAT = 1e-5  # quaternion from the CSV rotation vector (7 decimals).

SCHEMA_FILES = {
    "case": "case.schema.json",
    "plan": "plan.schema.json",
    "registration": "registration.schema.json",
    "console-event": "console-event.schema.json",
    "intrinsics": "intrinsics.schema.json",
}

# --------------------------------------------------------------------------------------
# Reporting
# --------------------------------------------------------------------------------------


class Report:
    """Collects results; prints each failure as it happens."""

    def __init__(self) -> None:
        self.passed = 0
        self.failures: list[str] = []
        self.section = "-"
        self.section_counts: dict[str, list[int]] = {}

    def begin(self, name: str) -> None:
        self.section = name
        self.section_counts.setdefault(name, [0, 0])

    def ok(self) -> None:
        self.passed += 1
        self.section_counts[self.section][0] += 1

    def fail(self, msg: str) -> None:
        line = f"FAIL [{self.section}] {msg}"
        self.failures.append(line)
        self.section_counts[self.section][1] += 1
        print(line, flush=True)

    def check(self, cond: bool, msg: str) -> bool:
        if cond:
            self.ok()
        else:
            self.fail(msg)
        return bool(cond)

    def close(self, what: str, got, want, tol: float, unit: str = "") -> bool:
        """Checks |got - want| <= tol elementwise; the message names the worst element."""
        g = np.asarray(got, dtype=np.float64)
        w = np.asarray(want, dtype=np.float64)
        if g.shape != w.shape:
            return self.check(False, f"{what}: shape {g.shape} != expected {w.shape}")
        if g.size == 0:
            return self.check(True, what)
        d = np.abs(g - w)
        bad = ~(d <= tol)  # NaN counts as bad
        if not bad.any():
            return self.check(True, what)
        idx = np.unravel_index(int(np.argmax(np.where(np.isnan(d), np.inf, d))), d.shape)
        return self.check(
            False,
            f"{what}: {int(bad.sum())} of {g.size} values off by more than {tol:g}{unit}; "
            f"worst at index {tuple(int(i) for i in idx)}: got {float(g[idx])!r}, expected {float(w[idx])!r} "
            f"(|diff| = {d[idx]:.3g}{unit})",
        )

    def equal(self, what: str, got, want) -> bool:
        return self.check(got == want, f"{what}: got {got!r}, expected {want!r}")


def run_section(rep: Report, name: str, fn, *args) -> None:
    rep.begin(name)
    t0 = time.perf_counter()
    try:
        fn(rep, *args)
    except Exception as e:  # a crash is a failure of this section, the others still run
        rep.fail(f"stopped by {type(e).__name__}: {e}\n" + traceback.format_exc(limit=4))
    dt = time.perf_counter() - t0
    p, f = rep.section_counts[name]
    status = "ok  " if f == 0 else "FAIL"
    print(f"{status} {name:<12} {p} passed, {f} failed ({dt:.2f} s)", flush=True)


# --------------------------------------------------------------------------------------
# Case context
# --------------------------------------------------------------------------------------


class Case:
    def __init__(self, root: Path) -> None:
        self.root = root
        with open(root / "case.toml", "rb") as f:
            self.manifest = tomllib.load(f)
        self.files = self.manifest.get("files", {})
        truth_path = root / "ground_truth" / "truth.json"
        self.truth = json.loads(truth_path.read_text()) if truth_path.exists() else None

    def path(self, key: str) -> Path | None:
        rel = self.files.get(key)
        return None if rel is None else self.root / rel

    def need_truth(self, rep: Report) -> bool:
        return rep.check(self.truth is not None, "ground_truth/truth.json is missing")


def mat(rows) -> np.ndarray:
    return np.asarray(rows, dtype=np.float64)


LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


# --------------------------------------------------------------------------------------
# 1. JSON Schemas
# --------------------------------------------------------------------------------------


def load_schemas(rep: Report, schema_dir: Path) -> dict:
    from jsonschema import Draft202012Validator

    validators = {}
    for key, name in SCHEMA_FILES.items():
        p = schema_dir / name
        if not rep.check(p.exists(), f"schema {p} is missing"):
            continue
        schema = json.loads(p.read_text())
        try:
            Draft202012Validator.check_schema(schema)
            rep.ok()
        except Exception as e:
            rep.fail(f"{name} is not a valid draft 2020-12 schema: {e}")
            continue
        rep.equal(f"{name} $schema", schema.get("$schema"), "https://json-schema.org/draft/2020-12/schema")
        rep.equal(f"{name} $id", schema.get("$id"), f"https://arthrocut.dev/schemas/{key}/v1")
        rep.check(bool(schema.get("title")) and bool(schema.get("description")), f"{name} needs title and description")
        validators[key] = Draft202012Validator(schema)
    return validators


def schema_errors(validator, instance) -> list[str]:
    errs = sorted(validator.iter_errors(instance), key=lambda e: list(e.absolute_path))
    return [f"{e.json_path}: {e.message}" for e in errs]


def validate_doc(rep: Report, validator, instance, what: str) -> None:
    errs = schema_errors(validator, instance)
    if not errs:
        rep.ok()
        return
    for e in errs[:20]:
        rep.fail(f"{what} does not match its schema: {e}")
    if len(errs) > 20:
        rep.fail(f"{what}: {len(errs) - 20} more schema errors not shown")


def schema_self_test(rep: Report, v: dict) -> None:
    """The schemas must reject what the contract forbids (guards the schemas themselves)."""
    base = {"t_ns": 1, "seq": 0}
    cut = {**base, "type": "command", "command": "CUT", "bone": "femur", "target_mm": [0, 0, 0], "plane": "tibial", "depth_mm": 5.0}
    ce = v.get("console-event")
    if ce is not None:
        good = [
            cut,
            {k: x for k, x in cut.items() if k not in ("plane", "depth_mm")} | {"command": "MOVE"},
            {k: x for k, x in cut.items() if k != "depth_mm"} | {"command": "MOVE", "purpose": "retract"},
            {**base, "type": "some_future_event", "anything": [1, 2]},
            {**base, "type": "sync", "source": "tracker", "frame": 12},
            {**base, "type": "sync", "source": "robot", "signal": "digital_out_0", "value": 1},
            {**base, "type": "case_end"},
        ]
        bad = {
            "CUT without depth_mm": {k: x for k, x in cut.items() if k != "depth_mm"},
            "CUT without plane": {k: x for k, x in cut.items() if k != "plane"},
            "ALIGN without plane": {k: x for k, x in cut.items() if k not in ("plane", "depth_mm")} | {"command": "ALIGN"},
            "unknown command verb": {**cut, "command": "SPIN"},
            "depth_mm on MOVE": {**cut, "command": "MOVE"},
            "purpose on CUT": {**cut, "purpose": "retract"},
            "unknown plane": {**cut, "plane": "patella"},
            "target_mm of 2": {**cut, "target_mm": [0, 0]},
            "known type with extra field": {**base, "type": "case_end", "extra": 1},
            "tracker sync with float frame": {**base, "type": "sync", "source": "tracker", "frame": 1.5},
            "robot sync without value": {**base, "type": "sync", "source": "robot", "signal": "digital_out_0"},
            "sync from unknown source": {**base, "type": "sync", "source": "camera", "frame": 1},
            "phase not a resection": {**base, "type": "phase_start", "phase": "lunch"},
            "unknown type without seq": {"t_ns": 1, "type": "x"},
            "float t_ns": {**base, "t_ns": 1.5, "type": "case_end"},
        }
        for ev in good:
            errs = schema_errors(ce, ev)
            rep.check(not errs, f"console-event schema rejects a valid event {ev}: {errs}")
        for why, ev in bad.items():
            rep.check(not ce.is_valid(ev), f"console-event schema accepts an invalid event ({why}): {ev}")
    cs = v.get("case")
    if cs is not None:
        m = {
            "format_version": 1, "case_id": "AC-1", "knee_side": "left",
            "files": {"plan": "plan.json", "registration": "r.json", "tracking": "t.csv", "console": "c.jsonl"},
            "tools": {"end_effector": "a", "femur": "b", "tibia": "c"},
            "clock": {"reference": "console", "tracker_frame_rate_hz": 60.0, "robot_rate_hz": 125, "camera_period_ms": 33.3},
            "robot": {"model": "UR5e", "csv_format": "ur_rtde", "joints": 6},
        }
        rep.check(not schema_errors(cs, m), f"case schema rejects a minimal valid manifest: {schema_errors(cs, m)}")
        def mod(path, value):
            d = json.loads(json.dumps(m))
            node = d
            for k in path[:-1]:
                node = node[k]
            node[path[-1]] = value
            return d
        bad = {
            "case_id with '.'": mod(["case_id"], "a.b"),
            "case_id of 65": mod(["case_id"], "a" * 65),
            "case_id with newline": mod(["case_id"], "abc\n"),
            "'..' path": mod(["files", "plan"], "a/../../plan.json"),
            "absolute path": mod(["files", "plan"], "/etc/plan.json"),
            "backslash path": mod(["files", "plan"], "a\\plan.json"),
            "empty path": mod(["files", "plan"], ""),
            "zero rate": mod(["clock", "robot_rate_hz"], 0),
            "negative rate": mod(["clock", "camera_period_ms"], -1.0),
            "infinite rate": mod(["clock", "tracker_frame_rate_hz"], float("inf")),
            "unknown key": mod(["clock", "skew"], 1),
            "blank tool": mod(["tools", "femur"], "  "),
            "format_version 2": mod(["format_version"], 2),
            "knee_side both": mod(["knee_side"], "both"),
        }
        for why, d in bad.items():
            rep.check(not cs.is_valid(d), f"case schema accepts an invalid manifest ({why})")
        rep.check(cs.is_valid(mod(["files", "plan"], "./a/..b/plan.json")), "case schema rejects './a/..b/plan.json'")


def mutations_must_fail(rep: Report, validator, doc, what: str, mutations: dict) -> None:
    """Each mutation of a (valid) document must be rejected by its schema."""
    if not validator.is_valid(doc):
        return  # reported by validate_doc already
    for why, fn in mutations.items():
        d = json.loads(json.dumps(doc))
        fn(d)
        rep.check(not validator.is_valid(d), f"{what} schema accepts an invalid document ({why})")


def check_schemas(rep: Report, case: Case, schema_dir: Path) -> None:
    v = load_schemas(rep, schema_dir)
    schema_self_test(rep, v)
    docs = {}
    for key in ("plan", "registration"):
        p = case.path(key)
        if p is not None and p.exists():
            docs[key] = json.loads(p.read_text())
    if case.path("rgbd") is not None and (case.path("rgbd") / "intrinsics.json").exists():
        docs["intrinsics"] = json.loads((case.path("rgbd") / "intrinsics.json").read_text())
    if "plan" in docs and "plan" in v:
        mutations_must_fail(rep, v["plan"], docs["plan"], "plan", {
            "five planes": lambda d: d["planes"].pop(),
            "duplicate plane id": lambda d: d["planes"][1].update(id=d["planes"][0]["id"]),
            "tibial plane on the femur": lambda d: [q.update(bone="femur") for q in d["planes"] if q["id"] == "tibial"],
            "unknown plane key": lambda d: d["planes"][0].update(colour="red"),
            "normal of 2": lambda d: d["planes"][0].update(normal=[1.0, 0.0]),
            "frame RAS": lambda d: d.update(frame="CT_RAS_mm"),
            "landmark without bone": lambda d: next(iter(d["landmarks"].values())).pop("bone"),
            "top-level extra key": lambda d: d.update(surgeon="x"),
        })
    if "registration" in docs and "registration" in v:
        mutations_must_fail(rep, v["registration"], docs["registration"], "registration", {
            "3×4 matrix": lambda d: d["femur_marker_from_ct"]["matrix"].pop(),
            "row of 3": lambda d: d["tibia_marker_from_ct"]["matrix"][0].pop(),
            "string entry": lambda d: d["blade_from_ee_marker"]["matrix"][0].__setitem__(0, "1"),
            "missing rms_mm": lambda d: d["robot_base_from_tracker"].pop("rms_mm"),
            "missing femur registration": lambda d: d.pop("femur_marker_from_ct"),
            "unknown transform": lambda d: d.update(patella_from_ct=d["femur_marker_from_ct"]),
            "null ct_from_mr": lambda d: d.update(ct_from_mr=None),
        })
    if "intrinsics" in docs and "intrinsics" in v:
        mutations_must_fail(rep, v["intrinsics"], docs["intrinsics"], "intrinsics", {
            "four coeffs": lambda d: d["color"]["coeffs"].pop(),
            "unknown distortion model": lambda d: d["depth"].update(model="fisheye9"),
            "float width": lambda d: d["color"].update(width=160.5),
            "zero depth_scale": lambda d: d.update(depth_scale=0),
            "missing device": lambda d: d.pop("device"),
            "extra stream key": lambda d: d["color"].update(fps=30),
        })
    if "case" in v:
        validate_doc(rep, v["case"], case.manifest, "case.toml")
    for key in ("plan", "registration"):
        p = case.path(key)
        if key in v and rep.check(p is not None and p.exists(), f"files.{key} ({p}) does not exist"):
            validate_doc(rep, v[key], json.loads(p.read_text()), p.name)
    rgbd = case.path("rgbd")
    if rgbd is not None and "intrinsics" in v:
        p = rgbd / "intrinsics.json"
        if rep.check(p.exists(), f"{p} does not exist"):
            validate_doc(rep, v["intrinsics"], json.loads(p.read_text()), "rgbd/intrinsics.json")
    p = case.path("console")
    if "console-event" in v and rep.check(p is not None and p.exists(), f"files.console ({p}) does not exist"):
        shown = 0
        bad_lines = 0
        n = 0
        for lineno, line in enumerate(p.read_text().splitlines(), 1):
            n += 1
            try:
                ev = json.loads(line)
            except json.JSONDecodeError as e:
                bad_lines += 1
                rep.fail(f"{p.name} line {lineno} is not JSON: {e}")
                continue
            errs = schema_errors(v["console-event"], ev)
            if errs:
                bad_lines += 1
                if shown < 20:
                    shown += 1
                    rep.fail(f"{p.name} line {lineno} does not match the console-event schema: {'; '.join(errs)}")
        if bad_lines > shown:
            rep.fail(f"{p.name}: {bad_lines - shown} more lines fail the schema, not shown")
        if bad_lines == 0:
            rep.ok()
        rep.check(n > 0, f"{p.name} is empty")


# --------------------------------------------------------------------------------------
# 1b. Console, plan and registration content (beyond the schemas)
# --------------------------------------------------------------------------------------


def check_console(rep: Report, case: Case) -> None:
    p = case.path("console")
    events = [json.loads(l) for l in p.read_text().splitlines()]
    seqs = [e.get("seq") for e in events]
    rep.check(seqs == list(range(len(events))), f"{p.name}: seq is not 0..{len(events) - 1} in line order")
    t = np.array([e.get("t_ns", 0) for e in events], dtype=np.int64)
    rep.check(bool(np.all(np.diff(t) >= 0)), f"{p.name}: t_ns decreases at line(s) {(np.nonzero(np.diff(t) < 0)[0] + 2).tolist()[:10]}")
    starts = [e for e in events if e.get("type") == "case_start"]
    ends = [e for e in events if e.get("type") == "case_end"]
    rep.check(len(starts) == 1 and events[0].get("type") == "case_start", f"{p.name}: expected one case_start as the first line")
    rep.check(len(ends) == 1 and events[-1].get("type") == "case_end", f"{p.name}: expected one case_end as the last line")
    if starts:
        rep.equal(f"{p.name} case_start.case_id", starts[0].get("case_id"), case.manifest.get("case_id"))
    # Phases pair up.
    open_phase = None
    for e in events:
        if e.get("type") == "phase_start":
            rep.check(open_phase is None, f"{p.name} seq {e['seq']}: phase_start {e['phase']} while {open_phase} is open")
            open_phase = e.get("phase")
        elif e.get("type") == "phase_end":
            rep.check(open_phase == e.get("phase"), f"{p.name} seq {e['seq']}: phase_end {e.get('phase')} but open phase is {open_phase}")
            open_phase = None
    rep.check(open_phase is None, f"{p.name}: phase {open_phase} never ends")
    if case.truth is None:
        return
    tr = case.truth
    # Commands = ground_truth/actions.json.
    ap = case.root / "ground_truth" / "actions.json"
    if ap.exists():
        actions = json.loads(ap.read_text())
        cmds = [e for e in events if e.get("type") == "command"]
        if rep.equal(f"{p.name} command count vs ground_truth/actions.json", len(cmds), len(actions)):
            for c, a in zip(cmds, actions):
                # The console rounds depth_mm to 0.001 mm; actions.json keeps the plan's value.
                got = (c["t_ns"], c["command"], c.get("plane"), c["bone"], c["target_mm"], "has depth_mm" if "depth_mm" in c else "no depth_mm")
                want = (a["t_ns"], a["command"], a["plane"], a["bone"], a["target_mm"], "has depth_mm" if a["depth_mm"] is not None else "no depth_mm")
                if rep.equal(f"{p.name} seq {c['seq']} command vs actions.json", got, want) and a["depth_mm"] is not None:
                    rep.close(f"{p.name} seq {c['seq']} depth_mm vs actions.json", c["depth_mm"], a["depth_mm"], 0.0005 + 1e-9, " mm")
    # Robot syncs = truth.robot_syncs.
    rs = [e for e in events if e.get("type") == "sync" and e.get("source") == "robot"]
    want = [(s["command_ref_ns"], s["value"]) for s in tr.get("robot_syncs", [])]
    rep.equal(f"{p.name} robot syncs (t_ns, value) vs truth.robot_syncs", [(e["t_ns"], e["value"]) for e in rs], want)
    # Tracker syncs name frames that exist.
    f0, f1 = tr["tracker"]["frames"]
    ts = [e["frame"] for e in events if e.get("type") == "sync" and e.get("source") == "tracker"]
    rep.check(len(ts) > 0, f"{p.name}: no tracker sync events")
    out = [f for f in ts if not f0 <= f <= f1]
    rep.check(not out, f"{p.name}: tracker sync frames outside the recorded range {f0}..{f1}: {out[:10]}")
    # Plan planes named by commands / phases exist in the plan.
    plan = json.loads(case.path("plan").read_text())
    ids = {q["id"] for q in plan["planes"]}
    used = {e["plane"] for e in events if e.get("type") == "command" and "plane" in e}
    rep.check(used <= ids, f"{p.name}: commands name planes not in plan.json: {sorted(used - ids)}")
    for e in events:
        if e.get("type") == "command" and e.get("command") == "CUT" and e.get("plane") in ids and "depth_mm" in e:
            q = next(q for q in plan["planes"] if q["id"] == e["plane"])
            rep.close(f"{p.name} seq {e['seq']} CUT depth_mm vs plan {q['id']}.cut_depth_mm", e["depth_mm"], q["cut_depth_mm"], 0.0005 + 1e-9, " mm")


def check_plan_registration(rep: Report, case: Case) -> None:
    plan = json.loads(case.path("plan").read_text())
    reg = json.loads(case.path("registration").read_text())
    for q in plan["planes"]:
        n = np.asarray(q["normal"])
        d = np.asarray(q["cut_direction"])
        rep.close(f"plan.json {q['id']} |normal|", np.linalg.norm(n), 1.0, 1e-9)
        rep.close(f"plan.json {q['id']} |cut_direction|", np.linalg.norm(d), 1.0, 1e-9)
        rep.close(f"plan.json {q['id']} normal·cut_direction", n @ d, 0.0, 1e-9)
        rep.close(f"plan.json {q['id']} normal·entry_mm − offset_mm", n @ np.asarray(q["entry_mm"]) - q["offset_mm"], 0.0, 1e-6, " mm")
    for key, t in reg.items():
        if not isinstance(t, dict):
            continue
        m = mat(t["matrix"])
        r = m[:3, :3]
        rep.close(f"registration.json {key} last row", m[3], [0, 0, 0, 1], 1e-12)
        rep.close(f"registration.json {key} RᵀR", r.T @ r, np.eye(3), 1e-9)
        rep.close(f"registration.json {key} det R", np.linalg.det(r), 1.0, 1e-9)
    if case.truth is None:
        return
    tr = case.truth
    rep.check(plan == tr["plan"], "plan.json differs from truth.json plan")
    w = tr["scenario"]["world"]
    for key in ("femur_marker_from_ct", "tibia_marker_from_ct", "blade_from_ee_marker"):
        rep.close(f"registration.json {key} vs truth", reg[key]["matrix"], w[key], 1e-9, " mm")
    if "ct_from_mr" in reg:
        rep.close("registration.json ct_from_mr vs truth.ct_from_mr", reg["ct_from_mr"]["matrix"], tr["ct_from_mr"], 1e-9, " mm")
    if "camera_from_tracker" in reg:
        rep.close("registration.json camera_from_tracker vs truth.camera_from_tracker", reg["camera_from_tracker"]["matrix"], tr["camera_from_tracker"], 1e-9, " mm")
    # robot_base_from_tracker = base_from_room · room_from_tracker.
    base_from_tracker = np.linalg.inv(mat(w["room_from_base"])) @ np.linalg.inv(mat(w["tracker_from_room"]))
    rep.close("registration.json robot_base_from_tracker vs truth world", reg["robot_base_from_tracker"]["matrix"], base_from_tracker, 1e-6, " mm")
    # Tool roles = truth tools.
    roles = {t["role"]: t["name"] for t in tr["tools"]}
    rep.equal("case.toml [tools] vs truth.tools", case.manifest["tools"], roles)


# --------------------------------------------------------------------------------------
# 2. DICOM
# --------------------------------------------------------------------------------------


def read_dicom_series(rep: Report, case: Case):
    """Returns (lps_from_index 4×4, HU volume [i, j, k]) or None."""
    import pydicom

    d = case.path("ct_dicom")
    files = sorted(x for x in d.rglob("*") if x.is_file())
    if not rep.check(len(files) > 0, f"{d}: no files"):
        return None
    dss = []
    unreadable = 0
    for f in files:
        try:
            dss.append(pydicom.dcmread(f))
        except Exception as e:
            unreadable += 1
            rep.fail(f"{f.relative_to(case.root)} does not open as DICOM: {e}")
    if unreadable == 0:
        rep.ok()
    if not dss:
        return None
    uids = {str(ds.SeriesInstanceUID) for ds in dss}
    rep.check(len(uids) == 1, f"{d.name}: {len(uids)} SeriesInstanceUIDs, expected 1: {sorted(uids)[:5]}")
    sop = [str(ds.SOPInstanceUID) for ds in dss]
    rep.check(len(set(sop)) == len(sop), f"{d.name}: duplicate SOPInstanceUIDs")
    rep.check({str(ds.Modality) for ds in dss} == {"CT"}, f"{d.name}: Modality is not CT in every file")
    iops = np.array([[float(x) for x in ds.ImageOrientationPatient] for ds in dss])
    rep.close(f"{d.name} ImageOrientationPatient equal in all files", iops, np.broadcast_to(iops[0], iops.shape), 1e-9)
    iop = iops[0]
    row_dir, col_dir = iop[:3], iop[3:]  # row_dir: increasing column index i
    normal = np.cross(row_dir, col_dir)
    rep.close(f"{d.name} IOP row/column direction norms", [np.linalg.norm(row_dir), np.linalg.norm(col_dir)], [1, 1], 1e-6)
    rep.close(f"{d.name} IOP orthogonality", row_dir @ col_dir, 0.0, 1e-6)
    ipp = np.array([[float(x) for x in ds.ImagePositionPatient] for ds in dss])
    order = np.argsort(ipp @ normal, kind="stable")
    dss = [dss[i] for i in order]
    ipp = ipp[order]
    ps = np.array([[float(x) for x in ds.PixelSpacing] for ds in dss])
    rep.close(f"{d.name} PixelSpacing equal in all files", ps, np.broadcast_to(ps[0], ps.shape), 1e-9)
    row_spacing, col_spacing = ps[0]  # DICOM: [spacing between rows, between columns]
    n = len(dss)
    for attr, want in (("BitsAllocated", 16), ("BitsStored", 12), ("HighBit", 11), ("PixelRepresentation", 0), ("SamplesPerPixel", 1)):
        got = {int(getattr(ds, attr)) for ds in dss}
        rep.equal(f"{d.name} {attr}", got, {want})
    rep.equal(f"{d.name} PhotometricInterpretation", {str(ds.PhotometricInterpretation) for ds in dss}, {"MONOCHROME2"})
    rows = {int(ds.Rows) for ds in dss}
    cols = {int(ds.Columns) for ds in dss}
    rep.check(len(rows) == 1 and len(cols) == 1, f"{d.name}: Rows/Columns differ between files: {rows} {cols}")
    nr, nc = rows.pop(), cols.pop()

    truth = case.truth
    if truth is not None:
        ct = truth["ct"]
        want = mat(ct["lps_from_index"])
        rep.equal(f"{d.name} dims (Columns, Rows, files)", [nc, nr, n], list(ct["dims"]))
        dz = np.linalg.norm(want[:3, 2])
        pos = ipp @ normal
        gaps = np.diff(pos)
        rep.close(f"{d.name} slice spacing (IPP·normal steps) vs |truth ct column 2|", gaps, np.full_like(gaps, dz), TOL_AFFINE_MM, " mm")

    aff = np.eye(4)
    aff[:3, 0] = row_dir * col_spacing
    aff[:3, 1] = col_dir * row_spacing
    aff[:3, 2] = (ipp[-1] - ipp[0]) / (n - 1) if n > 1 else normal * float(getattr(dss[0], "SliceThickness", 1.0))
    aff[:3, 3] = ipp[0]
    # Every slice origin must lie on the line the affine predicts (no shear, no gaps).
    pred = ipp[0] + np.outer(np.arange(n), aff[:3, 2])
    rep.close(f"{d.name} ImagePositionPatient of every slice vs affine", ipp, pred, TOL_AFFINE_MM, " mm")
    if truth is not None:
        rep.close(f"{d.name} index→LPS affine (IOP/IPP/PixelSpacing) vs truth ct.lps_from_index", aff, want, TOL_AFFINE_MM, " mm")

    # Pixels: raw 12-bit values, then HU.
    vol = np.empty((nc, nr, n), dtype=np.float64)
    bad_bits = []
    from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian

    native_le = (ExplicitVRLittleEndian, ImplicitVRLittleEndian)
    for k, ds in enumerate(dss):
        if ds.file_meta.TransferSyntaxUID in native_le:
            # The stored words themselves (pixel_array may mask bits above BitsStored).
            raw = np.frombuffer(ds.PixelData, dtype="<u2", count=nr * nc)
            if raw.max(initial=0) >= 1 << 12:
                bad_bits.append((k, int(raw.max())))
        pa = ds.pixel_array
        if pa.shape != (nr, nc):
            rep.fail(f"slice {k}: pixel_array shape {pa.shape}, expected {(nr, nc)}")
            return None
        hu = pa.astype(np.float64) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
        vol[:, :, k] = hu.T  # pixel_array is [row = j, column = i]
    rep.check(not bad_bits, f"{d.name}: stored values exceed 12 bits (BitsStored 12) in slices {bad_bits[:5]}")
    rep.check(len({str(getattr(ds, 'RescaleType', 'HU')) for ds in dss} - {"HU"}) == 0, f"{d.name}: RescaleType is not HU")
    rep.check(float(vol.min()) >= -1024 - 1e-9 and float(vol.max()) <= 3071 + 1e-9, f"{d.name}: HU range {vol.min()}..{vol.max()} outside -1024..3071")
    return aff, vol


# --------------------------------------------------------------------------------------
# 3. NIfTI
# --------------------------------------------------------------------------------------


def check_nifti_header(rep: Report, name: str, img) -> None:
    h = img.header
    sc, qc = int(h["sform_code"]), int(h["qform_code"])
    rep.check(sc > 0, f"{name}: sform_code = {sc}, expected > 0")
    rep.check(qc > 0, f"{name}: qform_code = {qc}, expected > 0")
    rep.close(f"{name}: qform affine vs sform affine", h.get_qform(), h.get_sform(), TOL_NIFTI_MM, " mm")


def check_imaging(rep: Report, case: Case) -> None:
    import nibabel as nib

    dicom = None
    if case.path("ct_dicom") is not None:
        dicom = read_dicom_series(rep, case)
    truth = case.truth
    p = case.path("ct_nifti")
    if p is not None:
        img = nib.load(p)
        name = p.name
        check_nifti_header(rep, name, img)
        if truth is not None:
            rep.equal(f"{name} shape vs truth ct.dims", list(img.shape), list(truth["ct"]["dims"]))
            rep.close(f"{name} affine (RAS) vs truth ct.lps_from_index in RAS", img.affine, LPS_TO_RAS @ mat(truth["ct"]["lps_from_index"]), TOL_NIFTI_MM, " mm")
        if dicom is not None:
            aff, hu = dicom
            rep.close(f"{name} affine (RAS) vs DICOM LPS affine with rows 0, 1 negated", img.affine, LPS_TO_RAS @ aff, TOL_NIFTI_MM, " mm")
            data = np.asarray(img.get_fdata())
            if rep.equal(f"{name} shape vs DICOM (Columns, Rows, slices)", data.shape, hu.shape):
                diff = data != hu
                if diff.any():
                    idx = tuple(int(x) for x in np.argwhere(diff)[0])
                    rep.fail(f"{name} get_fdata() differs from DICOM HU at {int(diff.sum())} voxels; first [i,j,k]={idx}: NIfTI {data[idx]}, DICOM {hu[idx]}")
                else:
                    rep.ok()
    p = case.path("mr_nifti")
    if p is not None:
        img = nib.load(p)
        check_nifti_header(rep, p.name, img)
        if truth is not None:
            rep.equal(f"{p.name} shape vs truth mr.dims", list(img.shape), list(truth["mr"]["dims"]))
            rep.close(f"{p.name} affine (RAS) vs truth mr.lps_from_index in RAS", img.affine, LPS_TO_RAS @ mat(truth["mr"]["lps_from_index"]), TOL_NIFTI_MM, " mm")
            data = np.asarray(img.dataobj)
            rep.check(np.isfinite(data).all() and data.max() > data.min(), f"{p.name}: data is constant or not finite")


# --------------------------------------------------------------------------------------
# 4. Robot: RTDE CSV + MCAP, two CDR decoders
# --------------------------------------------------------------------------------------


def read_rtde(path: Path):
    with open(path) as f:
        header = f.readline().split()
        lines = f.read().splitlines()
    lines = [l for l in lines if l.strip()]
    stamps = []
    for l in lines:
        s = l.split(" ", 1)[0]
        whole, _, frac = s.partition(".")
        stamps.append((int(whole) * 10**9 + int((frac + "000000000")[:9]) * (1 if not whole.startswith("-") else -1), len(frac)))
    data = np.loadtxt(lines, dtype=np.float64, ndmin=2) if lines else np.zeros((0, len(header)))
    return header, data, stamps


def rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    """Rotation vectors (N×3) → unit quaternions (N×4, x y z w)."""
    ang = np.linalg.norm(rv, axis=1)
    half = ang / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(ang > 1e-12, np.sin(half) / ang, 0.5)
    return np.column_stack([rv * s[:, None], np.cos(half)])


JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


def extract_fields(type_name: str, msgs: list) -> dict:
    """Decoded messages [(log_time, msg)] of one topic → plain arrays, sorted by log_time.

    Works on mcap_ros2's and on rosbags' message objects alike (same field names)."""
    msgs = sorted(msgs, key=lambda m: m[0])
    out = {
        "log_time": np.array([t for t, _ in msgs], dtype=np.int64),
        "stamp": np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in msgs], dtype=np.int64),
        "frame_id": sorted({m.header.frame_id for _, m in msgs}),
    }
    if type_name == JOINT_STATE:
        out["name"] = sorted({tuple(m.name) for _, m in msgs})
        for field in ("position", "velocity", "effort"):
            seqs = [getattr(m, field) for _, m in msgs]
            lens = {len(s) for s in seqs}
            out[field] = np.array([list(s) for s in seqs], dtype=np.float64) if len(lens) <= 1 else f"ragged lengths {sorted(lens)}"
    elif type_name == POSE_STAMPED:
        out["pose"] = np.array(
            [(p.x, p.y, p.z, q.x, q.y, q.z, q.w) for p, q in ((m.pose.position, m.pose.orientation) for _, m in msgs)],
            dtype=np.float64,
        ).reshape(-1, 7)
    return out


def decode_mcap(mcap_path: str, topic_types: dict, decoder: str) -> dict:
    """Reads every message of the MCAP and decodes those of `topic_types` with one of two
    independent CDR decoders: `mcap_ros2` (mcap's DecoderFactory, from the file's own
    ros2msg schemas) or `rosbags` (its bundled ROS 2 Humble type store, raw bytes only).

    Returns {"fields": {topic: extract_fields(...)}, "counts": {topic: n}, "in_order":
    {topic: bool}}. Runs in a worker process so the two decoders and the other sections
    share the cores."""
    from mcap.reader import make_reader

    msgs: dict[str, list] = {t: [] for t in topic_types}
    counts: dict[str, int] = {}
    with open(mcap_path, "rb") as f:
        if decoder == "mcap_ros2":
            from mcap_ros2.decoder import DecoderFactory

            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            # File order (no log-time merge heap); extract_fields sorts by log_time.
            for _, channel, message, dec in reader.iter_decoded_messages(log_time_order=False):
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if channel.topic in msgs:
                    msgs[channel.topic].append((message.log_time, dec))
        elif decoder == "rosbags":
            from rosbags.typesys import Stores, get_typestore

            store = get_typestore(Stores.ROS2_HUMBLE)
            for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if channel.topic in msgs:
                    msgs[channel.topic].append((message.log_time, store.deserialize_cdr(message.data, topic_types[channel.topic])))
        else:
            raise ValueError(decoder)
    in_order = {t: all(b[0] >= a[0] for a, b in zip(m, m[1:])) for t, m in msgs.items()}
    return {"fields": {t: extract_fields(topic_types[t], m) for t, m in msgs.items()}, "counts": counts, "in_order": in_order}


def robot_topics(case: Case) -> dict:
    topics = case.manifest.get("mcap", {})
    return {topics.get("joint_states", "/joint_states"): JOINT_STATE, topics.get("tcp_pose", "/tcp_pose"): POSE_STAMPED}


def compare_fields(rep: Report, what: str, a: dict, b: dict) -> None:
    for key in a:
        x, y = a[key], b.get(key)
        if isinstance(x, np.ndarray) and isinstance(y, np.ndarray):
            same = x.shape == y.shape and np.array_equal(x, y, equal_nan=True)
            detail = f"shapes {x.shape} vs {y.shape}" if x.shape != y.shape else f"{int(np.sum(x != y))} values differ"
        else:
            same, detail = x == y, f"{x!r} vs {y!r}"
        rep.check(same, f"{what} {key}: mcap_ros2 and rosbags decode differently ({detail})")


def check_robot(rep: Report, case: Case, futures: dict | None = None) -> None:
    from mcap.reader import make_reader

    csv_path = case.path("robot_csv")
    header, data, stamps = read_rtde(csv_path)
    col = {n: i for i, n in enumerate(header)}
    nj = int(case.manifest["robot"]["joints"])
    qcols = [f"actual_q_{i}" for i in range(nj)]
    tcols = [f"actual_TCP_pose_{i}" for i in range(6)]
    missing = [c for c in ["timestamp", *qcols, *tcols] if c not in col]
    if not rep.check(not missing, f"{csv_path.name}: columns missing: {missing}"):
        return
    rep.check(data.shape[1] == len(header), f"{csv_path.name}: {data.shape[1]} values per row, header has {len(header)}")
    n_rows = data.shape[0]
    if case.truth is not None:
        rep.equal(f"{csv_path.name} data rows vs truth robot.samples", n_rows, case.truth["robot"]["samples"])
    csv_ns = np.array([s for s, _ in stamps], dtype=np.int64)
    decimals = min((d for _, d in stamps), default=9)
    rep.check(bool(np.all(np.diff(csv_ns) > 0)), f"{csv_path.name}: timestamps not strictly increasing")

    mp = case.path("robot_mcap")
    if mp is None:
        return
    topic_types = robot_topics(case)
    t_js, t_pose = list(topic_types)
    with open(mp, "rb") as f:
        reader = make_reader(f)
        rep.equal(f"{mp.name} header profile", reader.get_header().profile, "ros2")
        summ = reader.get_summary()
    if not rep.check(summ is not None, f"{mp.name}: no summary section"):
        return
    schemas = {s.name: s for s in summ.schemas.values()}
    rep.equal(f"{mp.name} schema names", sorted(schemas), sorted([JOINT_STATE, POSE_STAMPED]))
    for s in schemas.values():
        rep.equal(f"{mp.name} schema {s.name} encoding", s.encoding, "ros2msg")
    chans = {c.topic: c for c in summ.channels.values()}
    rep.equal(f"{mp.name} topics", sorted(chans), sorted(topic_types))
    for c in chans.values():
        rep.equal(f"{mp.name} channel {c.topic} message_encoding", c.message_encoding, "cdr")
        if c.topic in topic_types:
            rep.equal(f"{mp.name} channel {c.topic} schema", summ.schemas[c.schema_id].name, topic_types[c.topic])

    results = {}
    for name in ("mcap_ros2", "rosbags"):
        fut = (futures or {}).get(name)
        results[name] = fut.result() if fut is not None else decode_mcap(str(mp), topic_types, name)
    counts = results["mcap_ros2"]["counts"]
    if summ.statistics is not None:
        want_counts = {t: summ.statistics.channel_message_counts.get(c.id) for t, c in chans.items()}
        rep.equal(f"{mp.name} statistics channel_message_counts vs messages read", want_counts, counts)
    rep.equal(f"{mp.name} message counts, rosbags pass vs mcap_ros2 pass", results["rosbags"]["counts"], counts)
    for t, ok in results["mcap_ros2"]["in_order"].items():
        rep.check(ok, f"{mp.name} {t}: messages not in log_time order in the file")
    dec = results["mcap_ros2"]["fields"]
    # Two independent CDR decoders must agree on every field of every message.
    for t in topic_types:
        compare_fields(rep, f"{mp.name} {t}", dec[t], results["rosbags"]["fields"][t])

    js, ps = dec[t_js], dec[t_pose]
    rep.equal(f"{mp.name} {t_js} joint-name sets", len(js["name"]), 1)
    if js["name"]:
        rep.equal(f"{mp.name} {t_js} joint count vs case.toml robot.joints", len(js["name"][0]), nj)
    frames = set(js["frame_id"]) | set(ps["frame_id"])
    rep.check(len(frames) == 1, f"{mp.name}: header.frame_id varies: {sorted(frames)}")
    for t in (t_js, t_pose):
        rep.equal(f"{mp.name} {t} message count vs {csv_path.name} data rows", counts.get(t), n_rows)
    half_ulp = 0 if decimals >= 9 else 10 ** (9 - decimals) // 2
    if counts.get(t_js) == n_rows and n_rows and isinstance(js["position"], np.ndarray):
        rep.close(f"{mp.name} {t_js} position vs {csv_path.name} actual_q_*", js["position"], data[:, [col[c] for c in qcols]], TOL_JOINT_RAD, " rad")
        rep.close(f"{mp.name} {t_js} header.stamp vs {csv_path.name} timestamp", js["stamp"], csv_ns, half_ulp, " ns")
    if counts.get(t_pose) == n_rows and n_rows:
        rep.close(f"{mp.name} {t_pose} position×1000 vs {csv_path.name} actual_TCP_pose_0..2×1000", ps["pose"][:, :3] * 1000.0, data[:, [col[c] for c in tcols[:3]]] * 1000.0, TOL_TCP_MM, " mm")
        rep.close(f"{mp.name} {t_pose} header.stamp vs {csv_path.name} timestamp", ps["stamp"], csv_ns, half_ulp, " ns")
        quat = ps["pose"][:, 3:]
        rep.close(f"{mp.name} {t_pose} |orientation|", np.linalg.norm(quat, axis=1), np.ones(n_rows), 1e-9)
        want = rotvec_to_quat(data[:, [col[c] for c in tcols[3:]]])
        sign = np.where(np.sum(quat * want, axis=1) < 0, -1.0, 1.0)
        rep.close(f"{mp.name} {t_pose} orientation vs {csv_path.name} actual_TCP_pose_3..5 (rotation vector, q ≡ −q)", quat * sign[:, None], want, TOL_QUAT)
    rep.check(bool(np.all(np.diff(js["log_time"]) > 0)), f"{mp.name} {t_js}: log_time not strictly increasing")




# --------------------------------------------------------------------------------------
# 5. RGB-D PNGs
# --------------------------------------------------------------------------------------


def png_ihdr(path: Path):
    with open(path, "rb") as f:
        head = f.read(33)
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    return w, h, head[24], head[25]  # width, height, bit depth, colour type


def check_rgbd(rep: Report, case: Case) -> None:
    from PIL import Image

    d = case.path("rgbd")
    intr = json.loads((d / "intrinsics.json").read_text())
    W, H = intr["color"]["width"], intr["color"]["height"]
    rep.equal("intrinsics.json depth size vs color size (aligned)", (intr["depth"]["width"], intr["depth"]["height"]), (W, H))
    with open(d / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    rep.check(len(rows) > 0, "frames.csv has no rows")
    counters = [int(r["frame_counter"]) for r in rows]
    rep.check(all(b > a for a, b in zip(counters, counters[1:])), "frames.csv frame_counter not increasing")
    if case.truth is not None:
        cam = case.truth["camera"]
        want = [cam["first_counter"] + n for n in range(cam["captured"]) if cam["first_counter"] + n not in set(cam["dropped"])]
        rep.check(counters == want, f"frames.csv counters ({len(counters)}) != truth camera captured minus dropped ({len(want)})")
        fd = case.root / "ground_truth" / "frame_drops.json"
        if fd.exists():
            rep.equal("ground_truth/frame_drops.json vs truth camera.dropped", json.loads(fd.read_text())["dropped_counters"], cam["dropped"])
    missing = []
    bad = []
    depth_bad = []
    n_valid = 0
    scale = intr["depth_scale"] * 1000.0  # mm per unit
    for r in rows:
        cp, dp = d / r["color"], d / r["depth"]
        if not cp.is_file() or not dp.is_file():
            missing += [str(x.relative_to(case.root)) for x in (cp, dp) if not x.is_file()]
            continue
        ih = png_ihdr(cp)
        if ih != (W, H, 8, 2):
            bad.append(f"{cp.name}: IHDR (w, h, bit depth, colour type) = {ih}, expected {(W, H, 8, 2)}")
        with Image.open(cp) as im:
            if im.mode != "RGB" or im.size != (W, H):
                bad.append(f"{cp.name}: Pillow mode {im.mode} size {im.size}, expected RGB {(W, H)}")
        ih = png_ihdr(dp)
        if ih != (W, H, 16, 0):
            bad.append(f"{dp.name}: IHDR (w, h, bit depth, colour type) = {ih}, expected {(W, H, 16, 0)}")
        with Image.open(dp) as im:
            if im.mode not in ("I;16", "I;16B", "I") or im.size != (W, H):
                bad.append(f"{dp.name}: Pillow mode {im.mode} size {im.size}, expected 16-bit grey (I;16) {(W, H)}")
            z = np.asarray(im).astype(np.float64) * scale
        nz = z[z > 0]
        n_valid += nz.size
        if nz.size and (nz.min() < 100 or nz.max() > 5000):
            depth_bad.append(f"{dp.name}: nonzero depth {nz.min():.0f}..{nz.max():.0f} mm")
    rep.check(not missing, f"frames.csv names {len(missing)} missing files: {missing[:10]}")
    for b in bad[:20]:
        rep.fail(b)
    if len(bad) > 20:
        rep.fail(f"{len(bad) - 20} more PNG format problems")
    if not bad:
        rep.ok()
    rep.check(not depth_bad, f"depth outside 100–5000 mm in {len(depth_bad)} frames: {depth_bad[:5]}")
    rep.check(n_valid > 0, "no depth pixel has a return in any frame")


# --------------------------------------------------------------------------------------
# 6. NDI Track CSV
# --------------------------------------------------------------------------------------


PORT_RE = re.compile(r"^Port 0x([0-9A-Fa-f]{2}): (.*?)(?:\s+s/n:(\S*))?$")


def check_ndi(rep: Report, case: Case) -> None:
    p = case.path("tracking")
    tools = case.manifest["tools"]
    n_tools = len(tools)
    with open(p, newline="") as f:
        rd = csv.reader(f)
        header = next(rd)
        rows = list(rd)
    rep.equal(f"{p.name} header first cell", header[0] if header else None, "Tools")
    ports = [(i, PORT_RE.match(c)) for i, c in enumerate(header) if c.startswith("Port 0x")]
    rep.check(all(m for _, m in ports), f"{p.name}: malformed Port cells: {[header[i] for i, m in ports if not m]}")
    names = [m.group(2).strip() for _, m in ports if m]
    rep.equal(f"{p.name} number of Port cells vs case.toml [tools]", len(ports), n_tools)
    for role, name in tools.items():
        rep.check(names.count(name) == 1, f"{p.name}: tools.{role} = {name!r} appears {names.count(name)} times in the Port cells {names}")
    if case.truth is not None:
        want = {f"0x{t['port']:02X}": (t["name"], t["serial"]) for t in case.truth["tools"]}
        got = {f"0x{m.group(1).upper()}": (m.group(2).strip(), m.group(3)) for _, m in ports if m}
        rep.equal(f"{p.name} Port cells (port → name, s/n) vs truth.tools", got, want)
    frame_cols = [i + 1 for i, _ in ports]
    rep.check(all(header[c] == "Frame" for c in frame_cols if c < len(header)), f"{p.name}: the cell after each Port cell is not 'Frame'")
    bad_count, bad_len, bad_port, bad_frame_eq = [], [], [], []
    frames = []
    for ln, r in enumerate(rows, 2):
        if not r:
            continue
        if r[0] != str(n_tools):
            bad_count.append(ln)
        if len(r) != len(header):
            bad_len.append(ln)
            continue
        if any(r[i] != header[i] for i, _ in ports):
            bad_port.append(ln)
        fs = {r[c] for c in frame_cols}
        if len(fs) != 1:
            bad_frame_eq.append(ln)
        frames.append(int(r[frame_cols[0]]))
    rep.check(len(rows) > 0, f"{p.name}: no data rows")
    rep.check(not bad_count, f"{p.name}: first cell != tool count {n_tools} on lines {bad_count[:10]} ({len(bad_count)} rows)")
    rep.check(not bad_len, f"{p.name}: row length != header length on lines {bad_len[:10]} ({len(bad_len)} rows)")
    rep.check(not bad_port, f"{p.name}: Port cells differ from the header on lines {bad_port[:10]}")
    rep.check(not bad_frame_eq, f"{p.name}: tools report different Frame numbers on lines {bad_frame_eq[:10]}")
    fr = np.array(frames, dtype=np.int64)
    steps = np.diff(fr)
    gaps = np.nonzero(steps != 1)[0]
    rep.check(gaps.size == 0, f"{p.name}: frames not consecutive at {[(int(fr[i]), int(fr[i + 1])) for i in gaps[:10]]} ({gaps.size} breaks)")
    if case.truth is not None and fr.size:
        rep.equal(f"{p.name} first/last frame vs truth tracker.frames", [int(fr[0]), int(fr[-1])], list(case.truth["tracker"]["frames"]))


# --------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("case_dir", type=Path, help="case folder (holds case.toml)")
    ap.add_argument("--schemas", type=Path, default=Path(__file__).resolve().parents[2] / "schemas", help="folder of the JSON Schemas (default: the repository's schemas/)")
    ap.add_argument("--no-parallel", action="store_true", help="decode the MCAP in this process instead of two worker processes")
    args = ap.parse_args(argv)
    root = args.case_dir
    rep = Report()
    t0 = time.perf_counter()
    rep.begin("case")
    try:
        case = Case(root)
        rep.ok()
    except Exception as e:
        rep.fail(f"cannot read {root / 'case.toml'}: {e}")
        print(f"check_case: {rep.passed} passed, {len(rep.failures)} failed")
        return 1
    case.need_truth(rep)
    print(f"checking {root} (case_id {case.manifest.get('case_id')!r})", flush=True)
    # Decoding the MCAP twice (the slowest step) runs in two worker processes while the
    # other sections run here.
    pool, futures = None, {}
    mp = case.path("robot_mcap")
    if mp is not None and mp.exists() and not args.no_parallel:
        try:
            from concurrent.futures import ProcessPoolExecutor

            pool = ProcessPoolExecutor(max_workers=2)
            for name in ("mcap_ros2", "rosbags"):
                futures[name] = pool.submit(decode_mcap, str(mp), robot_topics(case), name)
        except Exception as e:  # no multiprocessing here: decode in-process later
            print(f"note: no worker processes ({e}); decoding serially", flush=True)
            pool, futures = None, {}
    run_section(rep, "schemas", check_schemas, case, args.schemas)
    run_section(rep, "console", check_console, case)
    run_section(rep, "plan/reg", check_plan_registration, case)
    run_section(rep, "imaging", check_imaging, case)
    if case.path("rgbd") is not None:
        run_section(rep, "rgbd", check_rgbd, case)
    run_section(rep, "tracking", check_ndi, case)
    if case.path("robot_csv") is not None:  # last: waits for the worker processes
        run_section(rep, "robot", check_robot, case, futures)
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)
    dt = time.perf_counter() - t0
    print(f"{len(rep.failures)} failure(s) in {dt:.1f} s" if rep.failures else f"all checks passed in {dt:.1f} s")
    print(f"check_case: {rep.passed} passed, {len(rep.failures)} failed")
    return 1 if rep.failures else 0


if __name__ == "__main__":
    sys.exit(main())
