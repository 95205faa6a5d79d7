//! The `timeline` shard family: the aligned case, one row per grid step — what non-LLM
//! baselines (Diffusion Policy and the like) train on. Every cell the timeline marks invalid,
//! or holds as NaN, is a null in the file (never a NaN); ages are null where their cell is.
//!
//! The robot's joint count sets the length of `q_rad`, `qd_rad_s` and `tau_nm`: the spec
//! keeps it as the parameter `joints` (`fixed_size_list<float64, joints>`) and every file
//! records it in the metadata key `arthrocut.joints`; [`timeline_schema`] binds it.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float64Array, Int32Array, Int64Array, RecordBatch,
    StringArray,
};
use arrow_buffer::NullBuffer;
use arrow_schema::{DataType, Field};

use super::parquet::{
    KEY_CASE_ID, KEY_REGISTRY_HASH, KEY_SCHEMA_VERSION, KEY_SHARD, KEY_VERSION, ShardMeta,
};
use super::schema::{FieldSpec, FieldType, ListLen, ShardSchema};
use crate::align::query::Invalid;
use crate::align::timeline::{PoseColumn, RelativeColumn, Timeline};
use crate::error::{Error, Result};

/// Family name (`arthrocut.shard`).
pub const TIMELINE_FAMILY: &str = "timeline";
/// Version of the `timeline` schema.
pub const TIMELINE_SCHEMA_VERSION: u32 = 1;
/// Metadata key of the joint count.
pub const KEY_JOINTS: &str = "arthrocut.joints";
/// Metadata key of the grid step, ns.
pub const KEY_STEP_NS: &str = "arthrocut.step_ns";

/// Pseudo-path named by errors about an inconsistent in-memory timeline.
const SOURCE: &str = "<timeline>";

/// Tool column prefixes and the timeline column each comes from.
const TOOLS: [&str; 3] = ["ee", "femur", "tibia"];
/// Relative pose column prefixes.
const RELATIVE: [&str; 3] = ["femur_from_ee", "tibia_from_ee", "femur_from_tibia"];

/// Name of an [`Invalid`] variant as written in `<tool>_invalid_reason`.
pub fn invalid_reason(why: &Invalid) -> &'static str {
    match why {
        Invalid::OutsideSpan => "outside_span",
        Invalid::NeighbourInvalid => "neighbour_invalid",
        Invalid::GapTooLong { .. } => "gap_too_long",
        Invalid::RotationJump { .. } => "rotation_jump",
    }
}

fn spec(
    name: String,
    t: FieldType,
    nullable: bool,
    unit: Option<&str>,
    meaning: String,
) -> FieldSpec {
    FieldSpec {
        name,
        data_type: t,
        nullable,
        unit: unit.map(str::to_string),
        meaning,
    }
}

fn list(n: usize) -> FieldType {
    FieldType::Float64List(ListLen::Fixed(n))
}

fn joints_list() -> FieldType {
    FieldType::Float64List(ListLen::Param("joints".into()))
}

/// The `timeline` spec with the joint count as the parameter `joints` (as committed in
/// `schemas/shards/timeline.schema.json`).
pub fn timeline_spec() -> ShardSchema {
    use FieldType::*;
    let mut f = vec![
        spec(
            "t_ns".into(),
            Int64,
            false,
            Some("ns"),
            "time of the grid step on the reference (console) clock".into(),
        ),
        spec(
            "step".into(),
            Int64,
            false,
            None,
            "index of the grid step, 0-based".into(),
        ),
    ];
    let tool_names = ["end-effector (saw) marker", "femur marker", "tibia marker"];
    for (p, what) in TOOLS.iter().zip(tool_names) {
        f.push(spec(
            format!("{p}_valid"),
            Bool,
            false,
            None,
            format!("the {what} has an interpolated pose at this step"),
        ));
        f.push(spec(
            format!("{p}_age_ns"),
            Int64,
            true,
            Some("ns"),
            format!("signed age of the nearest {what} sample used (step time − sample time); null where invalid"),
        ));
        f.push(spec(
            format!("{p}_invalid_reason"),
            Utf8,
            true,
            None,
            "why there is no pose: outside_span, neighbour_invalid, gap_too_long or rotation_jump; null where valid".into(),
        ));
        f.push(spec(
            format!("{p}_rotation_wxyz"),
            list(4),
            true,
            None,
            format!("unit quaternion [w, x, y, z] of tracker_from_{p}; null where invalid"),
        ));
        f.push(spec(
            format!("{p}_translation_mm"),
            list(3),
            true,
            Some("mm"),
            format!("translation [x, y, z] of tracker_from_{p}; null where invalid"),
        ));
    }
    f.extend([
        spec(
            "robot_valid".into(),
            Bool,
            false,
            None,
            "the robot log has a row interpolated at this step".into(),
        ),
        spec(
            "robot_age_ns".into(),
            Int64,
            true,
            Some("ns"),
            "signed age of the nearest robot sample; null where invalid".into(),
        ),
        spec(
            "q_rad".into(),
            joints_list(),
            true,
            Some("rad"),
            "joint positions; null where the robot row is invalid".into(),
        ),
        spec(
            "qd_rad_s".into(),
            joints_list(),
            true,
            Some("rad/s"),
            "joint velocities; null where invalid or when the log has none".into(),
        ),
        spec(
            "tau_nm".into(),
            joints_list(),
            true,
            Some("N.m"),
            "joint torques; null where invalid or when the log has none".into(),
        ),
        spec(
            "rgbd_frame".into(),
            Int32,
            true,
            None,
            "index of the RGB-D frame within half a frame period; null: no frame".into(),
        ),
        spec(
            "rgbd_age_ns".into(),
            Int64,
            true,
            Some("ns"),
            "signed age of that frame; null where there is no frame".into(),
        ),
        spec(
            "phase_plane".into(),
            Utf8,
            true,
            None,
            "planned plane of the phase in progress; null between phases".into(),
        ),
        spec(
            "command_index".into(),
            Int32,
            true,
            None,
            "index into the console events of the motion command landing on this step".into(),
        ),
    ]);
    for r in RELATIVE {
        let (a, b) = r.split_once("_from_").unwrap_or((r, r));
        f.push(spec(
            format!("{r}_valid"),
            Bool,
            false,
            None,
            format!("both the {a} and the {b} markers are valid"),
        ));
        f.push(spec(
            format!("{r}_rotation_wxyz"),
            list(4),
            true,
            None,
            format!(
                "unit quaternion [w, x, y, z] of {a}_marker_from_{b}_marker; null where invalid"
            ),
        ));
        f.push(spec(
            format!("{r}_translation_mm"),
            list(3),
            true,
            Some("mm"),
            format!("translation of {a}_marker_from_{b}_marker; null where invalid"),
        ));
    }
    f.extend([
        spec(
            "blade_plane".into(),
            Utf8,
            true,
            None,
            "planned plane the blade is measured against (the active phase's); null when none or a pose is missing".into(),
        ),
        spec(
            "blade_distance_mm".into(),
            Float64,
            true,
            Some("mm"),
            "signed distance of the blade origin from that plane along its normal (positive on the resected side)".into(),
        ),
        spec(
            "blade_angle_deg".into(),
            Float64,
            true,
            Some("deg"),
            "angle between the blade normal and the plane normal, 0..90".into(),
        ),
    ]);
    ShardSchema {
        family: TIMELINE_FAMILY.into(),
        version: TIMELINE_SCHEMA_VERSION,
        parameters: BTreeMap::from([(
            "joints".into(),
            format!("joint count of the robot (file metadata {KEY_JOINTS})"),
        )]),
        fields: f,
        metadata_keys: [
            KEY_SCHEMA_VERSION,
            KEY_SHARD,
            KEY_REGISTRY_HASH,
            KEY_VERSION,
            KEY_CASE_ID,
            KEY_JOINTS,
            KEY_STEP_NS,
        ]
        .map(str::to_string)
        .to_vec(),
    }
}

/// The `timeline` schema for a robot with `joints` joints.
pub fn timeline_schema(joints: usize) -> ShardSchema {
    timeline_spec().bind("joints", joints)
}

/// The file metadata of `t`'s timeline shard for case `case_id`.
pub fn timeline_meta(t: &Timeline, case_id: &str, registry_hash: &str) -> ShardMeta {
    ShardMeta {
        family: TIMELINE_FAMILY.into(),
        schema_version: TIMELINE_SCHEMA_VERSION,
        registry_hash: registry_hash.into(),
        case_id: Some(case_id.into()),
        extra: BTreeMap::from([
            (KEY_JOINTS.into(), t.joints.to_string()),
            (KEY_STEP_NS.into(), t.grid.step_ns.to_string()),
        ]),
    }
}

fn check_len(name: &str, have: usize, want: usize) -> Result<()> {
    if have != want {
        return Err(Error::invalid(
            SOURCE,
            format!("column {name} has {have} values, the grid {want} steps"),
        ));
    }
    Ok(())
}

/// A `FixedSizeList<f64, width>` column of `rows` rows from row-major `values`; a row is null
/// where `valid` says so or any of its values is not finite. `None` (a quantity the log does
/// not have): all null.
fn list_column(
    name: &str,
    values: Option<&[f64]>,
    width: usize,
    rows: usize,
    valid: impl Fn(usize) -> bool,
) -> Result<ArrayRef> {
    if let Some(v) = values {
        check_len(name, v.len(), rows * width)?;
    }
    let mut flat = Vec::with_capacity(rows * width);
    let mut present = Vec::with_capacity(rows);
    for k in 0..rows {
        match values.map(|v| &v[k * width..(k + 1) * width]) {
            Some(r) if valid(k) && r.iter().all(|x| x.is_finite()) => {
                flat.extend_from_slice(r);
                present.push(true);
            }
            _ => {
                flat.extend(std::iter::repeat_n(0.0, width));
                present.push(false);
            }
        }
    }
    let size = i32::try_from(width)
        .map_err(|_| Error::invalid(SOURCE, format!("column {name}: {width} values per row")))?;
    FixedSizeListArray::try_new(
        Arc::new(Field::new_list_field(DataType::Float64, true)),
        size,
        Arc::new(Float64Array::from(flat)),
        Some(NullBuffer::from(present)),
    )
    .map(|a| Arc::new(a) as ArrayRef)
    .map_err(|e| Error::invalid(SOURCE, format!("column {name}: {e}")))
}

fn pose_lists(
    prefix: &str,
    valid: &[bool],
    rotation: &[[f64; 4]],
    translation: &[[f64; 3]],
    rows: usize,
) -> Result<[ArrayRef; 2]> {
    check_len(&format!("{prefix}_valid"), valid.len(), rows)?;
    Ok([
        list_column(
            &format!("{prefix}_rotation_wxyz"),
            Some(rotation.as_flattened()),
            4,
            rows,
            |k| valid[k],
        )?,
        list_column(
            &format!("{prefix}_translation_mm"),
            Some(translation.as_flattened()),
            3,
            rows,
            |k| valid[k],
        )?,
    ])
}

fn tool_columns(prefix: &str, c: &PoseColumn, rows: usize) -> Result<Vec<ArrayRef>> {
    check_len(&format!("{prefix}_invalid_reason"), c.invalid.len(), rows)?;
    check_len(&format!("{prefix}_age_ns"), c.age_ns.len(), rows)?;
    let [rotation, translation] =
        pose_lists(prefix, &c.valid, &c.rotation_wxyz, &c.translation_mm, rows)?;
    Ok(vec![
        Arc::new(BooleanArray::from(c.valid.clone())),
        Arc::new(Int64Array::from_iter(
            (0..rows).map(|k| c.valid[k].then_some(c.age_ns[k])),
        )),
        Arc::new(StringArray::from_iter(
            c.invalid.iter().map(|w| w.as_ref().map(invalid_reason)),
        )),
        rotation,
        translation,
    ])
}

fn relative_columns(prefix: &str, c: &RelativeColumn, rows: usize) -> Result<Vec<ArrayRef>> {
    let [rotation, translation] =
        pose_lists(prefix, &c.valid, &c.rotation_wxyz, &c.translation_mm, rows)?;
    Ok(vec![
        Arc::new(BooleanArray::from(c.valid.clone())),
        rotation,
        translation,
    ])
}

fn index_i32(name: &str, v: &[Option<u32>]) -> Result<ArrayRef> {
    let values = v
        .iter()
        .map(|x| {
            x.map(|i| {
                i32::try_from(i).map_err(|_| {
                    Error::invalid(SOURCE, format!("column {name}: index {i} exceeds int32"))
                })
            })
            .transpose()
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Arc::new(Int32Array::from(values)))
}

/// `None` for a quantity the log does not have (an empty column).
fn optional(v: &[f64]) -> Option<&[f64]> {
    (!v.is_empty()).then_some(v)
}

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// The `timeline` shard rows of `t`, with the schema of [`timeline_schema`]`(t.joints)`.
/// A timeline whose columns do not all have one value per grid step is an error.
pub fn timeline_batch(t: &Timeline) -> Result<RecordBatch> {
    let n = t.grid.len;
    let j = t.joints;
    let schema = Arc::new(timeline_schema(j).to_arrow()?);
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values((0..n).map(|k| t.grid.t(k)))),
        Arc::new(Int64Array::from_iter_values(0..n as i64)),
    ];
    for (p, c) in TOOLS.iter().zip([&t.end_effector, &t.femur, &t.tibia]) {
        cols.extend(tool_columns(p, c, n)?);
    }
    check_len("robot_valid", t.robot_valid.len(), n)?;
    check_len("robot_age_ns", t.robot_age_ns.len(), n)?;
    let rv = |k: usize| t.robot_valid[k];
    cols.push(Arc::new(BooleanArray::from(t.robot_valid.clone())));
    cols.push(Arc::new(Int64Array::from_iter(
        (0..n).map(|k| rv(k).then_some(t.robot_age_ns[k])),
    )));
    cols.push(list_column("q_rad", Some(&t.q_rad), j, n, rv)?);
    cols.push(list_column("qd_rad_s", optional(&t.qd_rad_s), j, n, rv)?);
    cols.push(list_column("tau_nm", optional(&t.tau_nm), j, n, rv)?);
    check_len("rgbd_frame", t.rgbd_frame.len(), n)?;
    check_len("rgbd_age_ns", t.rgbd_age_ns.len(), n)?;
    cols.push(index_i32("rgbd_frame", &t.rgbd_frame)?);
    cols.push(Arc::new(Int64Array::from_iter(
        (0..n).map(|k| t.rgbd_frame[k].map(|_| t.rgbd_age_ns[k])),
    )));
    check_len("phase_plane", t.phase_plane.len(), n)?;
    cols.push(Arc::new(StringArray::from(t.phase_plane.clone())));
    check_len("command_index", t.command.len(), n)?;
    cols.push(index_i32("command_index", &t.command)?);
    for (p, c) in RELATIVE
        .iter()
        .zip([&t.femur_from_ee, &t.tibia_from_ee, &t.femur_from_tibia])
    {
        cols.extend(relative_columns(p, c, n)?);
    }
    check_len("blade_plane", t.blade_plane.len(), n)?;
    cols.push(Arc::new(StringArray::from_iter(
        t.blade_plane.iter().map(|b| b.map(|b| b.plane)),
    )));
    cols.push(Arc::new(Float64Array::from_iter(
        t.blade_plane
            .iter()
            .map(|b| b.and_then(|b| finite(b.distance_mm))),
    )));
    cols.push(Arc::new(Float64Array::from_iter(
        t.blade_plane
            .iter()
            .map(|b| b.and_then(|b| finite(b.angle_deg))),
    )));
    RecordBatch::try_new(schema, cols)
        .map_err(|e| Error::invalid(SOURCE, format!("timeline shard: {e}")))
}

#[cfg(test)]
mod tests {
    use std::path::Path;
    use std::sync::OnceLock;

    use arrow_array::Array;
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float64Type, Int32Type, Int64Type};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    use super::*;
    use crate::export::parquet::{ParquetOptions, read_shard_schema, write_shard};
    use crate::export::schema::check;
    use crate::ingest::case_streams::{Case, read_streams};
    use crate::ingest::preop::{read_plan, read_registration};

    /// fixtures/tiny aligned as `arthrocut inspect` does, once per test binary.
    fn tiny() -> &'static (String, Timeline) {
        static TL: OnceLock<(String, Timeline)> = OnceLock::new();
        TL.get_or_init(|| {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny");
            let case = Case::open(&dir).unwrap();
            let streams = read_streams(&case).unwrap();
            let plan =
                read_plan(&case.path(&case.manifest.files.plan), &Default::default()).unwrap();
            let reg = read_registration(
                &case.path(&case.manifest.files.registration),
                &Default::default(),
            )
            .unwrap();
            let a =
                crate::align::run::align_case(&case, &streams, &plan, &reg, &Default::default())
                    .unwrap();
            (case.manifest.case_id.clone(), a.timeline)
        })
    }

    fn write(dir: &Path, name: &str) -> crate::export::parquet::ShardInfo {
        let (id, t) = tiny();
        let batch = timeline_batch(t).unwrap();
        let meta = timeline_meta(t, id, &crate::tokenize::registry::registry_doc().hash);
        let opts = ParquetOptions {
            rows_per_group: 256,
            ..Default::default()
        };
        write_shard(&dir.join(name), &batch.schema(), [Ok(batch)], &meta, &opts).unwrap()
    }

    fn list_row(c: &FixedSizeListArray, k: usize) -> Option<Vec<f64>> {
        c.is_valid(k)
            .then(|| c.value(k).as_primitive::<Float64Type>().values().to_vec())
    }

    /// NaN-filled (or absent) timeline rows ↔ null; finite rows equal bit for bit.
    fn same_list(name: &str, c: &FixedSizeListArray, k: usize, want: Option<&[f64]>) {
        let want = want.filter(|w| w.iter().all(|x| x.is_finite()));
        assert_eq!(list_row(c, k).as_deref(), want, "{name} row {k}");
    }

    #[test]
    fn the_tiny_timeline_shard_reads_back_equal() {
        let (id, t) = tiny();
        let dir = tempfile::tempdir().unwrap();
        let info = write(dir.path(), "timeline.parquet");
        let n = t.grid.len;
        assert_eq!(info.rows, n as u64);

        // Footer: metadata and schema conform to the spec.
        let footer = read_shard_schema(&info.path).unwrap();
        assert_eq!(footer.rows, n as u64);
        assert_eq!(footer.row_groups, n.div_ceil(256));
        assert_eq!(footer.metadata[KEY_CASE_ID], *id);
        assert_eq!(footer.metadata[KEY_JOINTS], t.joints.to_string());
        assert_eq!(footer.metadata[KEY_STEP_NS], "25000000");
        assert_eq!(footer.metadata[KEY_SHARD], "timeline");
        let problems = check(&footer.schema, &footer.metadata, &timeline_spec());
        assert!(problems.is_empty(), "{problems:?}");
        assert_eq!(
            footer.schema.field_with_name("tau_nm").unwrap().metadata()["unit"],
            "N.m"
        );

        // Every value.
        let file = std::fs::File::open(&info.path).unwrap();
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .unwrap()
            .build()
            .unwrap();
        let mut k0 = 0;
        let (mut nulls, mut valid_poses) = (0usize, 0usize);
        for b in reader {
            let b = b.unwrap();
            let col = |name: &str| {
                b.column_by_name(name)
                    .unwrap_or_else(|| panic!("no column {name}"))
                    .clone()
            };
            let i64s = |name: &str| col(name).as_primitive::<Int64Type>().clone();
            let i32s = |name: &str| col(name).as_primitive::<Int32Type>().clone();
            let f64s = |name: &str| col(name).as_primitive::<Float64Type>().clone();
            let bools = |name: &str| col(name).as_boolean().clone();
            let strs = |name: &str| col(name).as_string::<i32>().clone();
            let lists = |name: &str| col(name).as_fixed_size_list().clone();
            for i in 0..b.num_rows() {
                let k = k0 + i;
                assert_eq!(i64s("t_ns").value(i), t.grid.t(k));
                assert_eq!(i64s("step").value(i), k as i64);
                for (p, c) in TOOLS.iter().zip([&t.end_effector, &t.femur, &t.tibia]) {
                    let v = c.valid[k];
                    valid_poses += v as usize;
                    assert_eq!(bools(&format!("{p}_valid")).value(i), v);
                    let age = i64s(&format!("{p}_age_ns"));
                    assert_eq!(
                        age.is_valid(i).then(|| age.value(i)),
                        v.then_some(c.age_ns[k])
                    );
                    let why = strs(&format!("{p}_invalid_reason"));
                    assert_eq!(
                        why.is_valid(i).then(|| why.value(i)),
                        c.invalid[k].as_ref().map(invalid_reason),
                        "{p} row {k}"
                    );
                    let r = lists(&format!("{p}_rotation_wxyz"));
                    nulls += r.is_null(i) as usize;
                    assert_eq!(r.is_valid(i), v, "{p} row {k}");
                    same_list(p, &r, i, Some(&c.rotation_wxyz[k]));
                    same_list(
                        p,
                        &lists(&format!("{p}_translation_mm")),
                        i,
                        Some(&c.translation_mm[k]),
                    );
                }
                let rv = t.robot_valid[k];
                assert_eq!(bools("robot_valid").value(i), rv);
                let age = i64s("robot_age_ns");
                assert_eq!(
                    age.is_valid(i).then(|| age.value(i)),
                    rv.then_some(t.robot_age_ns[k])
                );
                let j = t.joints;
                let rows = |v: &[f64]| (!v.is_empty()).then(|| v[k * j..(k + 1) * j].to_vec());
                for (name, v) in [
                    ("q_rad", &t.q_rad),
                    ("qd_rad_s", &t.qd_rad_s),
                    ("tau_nm", &t.tau_nm),
                ] {
                    let want = rows(v).filter(|_| rv);
                    same_list(name, &lists(name), i, want.as_deref());
                }
                let f = i32s("rgbd_frame");
                assert_eq!(f.is_valid(i).then(|| f.value(i) as u32), t.rgbd_frame[k]);
                let a = i64s("rgbd_age_ns");
                assert_eq!(
                    a.is_valid(i).then(|| a.value(i)),
                    t.rgbd_frame[k].map(|_| t.rgbd_age_ns[k])
                );
                let ph = strs("phase_plane");
                assert_eq!(ph.is_valid(i).then(|| ph.value(i)), t.phase_plane[k]);
                let c = i32s("command_index");
                assert_eq!(c.is_valid(i).then(|| c.value(i) as u32), t.command[k]);
                for (p, c) in
                    RELATIVE
                        .iter()
                        .zip([&t.femur_from_ee, &t.tibia_from_ee, &t.femur_from_tibia])
                {
                    assert_eq!(bools(&format!("{p}_valid")).value(i), c.valid[k]);
                    same_list(
                        p,
                        &lists(&format!("{p}_rotation_wxyz")),
                        i,
                        Some(&c.rotation_wxyz[k]),
                    );
                    same_list(
                        p,
                        &lists(&format!("{p}_translation_mm")),
                        i,
                        Some(&c.translation_mm[k]),
                    );
                }
                let bp = strs("blade_plane");
                let (d, g) = (f64s("blade_distance_mm"), f64s("blade_angle_deg"));
                let want = t.blade_plane[k];
                assert_eq!(bp.is_valid(i).then(|| bp.value(i)), want.map(|b| b.plane));
                assert_eq!(
                    d.is_valid(i).then(|| d.value(i)),
                    want.map(|b| b.distance_mm)
                );
                assert_eq!(g.is_valid(i).then(|| g.value(i)), want.map(|b| b.angle_deg));
            }
            k0 += b.num_rows();
        }
        assert_eq!(k0, n);
        // The fixture exercises both branches.
        assert!(
            nulls > 0 && valid_poses > 0,
            "{nulls} null, {valid_poses} valid poses"
        );
        assert!(t.blade_plane.iter().any(Option::is_some));
        assert!(t.command.iter().any(Option::is_some));
    }

    #[test]
    fn two_writes_are_byte_identical_and_leave_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let a = write(dir.path(), "a.parquet");
        let b = write(dir.path(), "b.parquet");
        assert_eq!((a.bytes, &a.blake3), (b.bytes, &b.blake3));
        assert_eq!(
            std::fs::read(&a.path).unwrap(),
            std::fs::read(&b.path).unwrap()
        );
        let mut names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["a.parquet", "b.parquet"]);
        eprintln!(
            "timeline shard of fixtures/tiny: {} rows, {} bytes",
            a.rows, a.bytes
        );
    }

    #[test]
    fn an_inconsistent_timeline_is_an_error_not_a_panic() {
        let mut t = tiny().1.clone();
        t.q_rad.pop();
        let e = timeline_batch(&t).unwrap_err();
        assert!(e.to_string().contains("q_rad"), "{e}");
        let mut t = tiny().1.clone();
        t.femur.invalid.pop();
        let e = timeline_batch(&t).unwrap_err();
        assert!(e.to_string().contains("femur_invalid_reason"), "{e}");
        let mut t = tiny().1.clone();
        t.rgbd_frame[0] = Some(u32::MAX);
        let e = timeline_batch(&t).unwrap_err();
        assert!(e.to_string().contains("rgbd_frame"), "{e}");
    }

    #[test]
    fn the_spec_binds_joints_and_names_every_column_once() {
        let s = timeline_schema(6);
        assert!(s.parameters.is_empty());
        let arrow = s.to_arrow().unwrap();
        assert_eq!(
            arrow.field_with_name("q_rad").unwrap().data_type(),
            &DataType::FixedSizeList(Arc::new(Field::new_list_field(DataType::Float64, true)), 6)
        );
        let mut names: Vec<_> = s.fields.iter().map(|f| f.name.as_str()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), s.fields.len());
    }
}
