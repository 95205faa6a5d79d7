//! Shard schemas as data: each family's columns (name, type, nullability, unit, meaning) and
//! required file metadata keys, convertible to an Arrow [`Schema`] (the unit lands in the
//! field metadata under `unit`), serialized to `schemas/shards/<family>.schema.json`, and
//! checked against what a file actually holds ([`check`]), every drift reported.
//!
//! A list length may be a parameter (`fixed_size_list<float64, joints>`): the spec then needs
//! the file metadata key `arthrocut.<parameter>` and [`ShardSchema::bind`] turns it into a
//! number. The committed JSON files keep the parameter; [`check`] binds it from the file.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;
use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};

use super::parquet::{KEY_PREFIX, KEY_SCHEMA_VERSION, KEY_SHARD};
use crate::error::{Error, IoContext, Result};

/// Field metadata key holding a column's unit.
pub const UNIT_KEY: &str = "unit";

/// Length of a fixed-size list: a number, or a parameter bound from file metadata.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ListLen {
    /// A fixed length.
    Fixed(usize),
    /// Named by the metadata key `arthrocut.<name>`.
    Param(String),
}

/// A column type, written in JSON as its canonical string (`bool`, `int32`, `int64`,
/// `float64`, `utf8`, `fixed_size_list<float64, N>`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum FieldType {
    /// Arrow `Boolean`.
    Bool,
    /// Arrow `Int32`.
    Int32,
    /// Arrow `Int64`.
    Int64,
    /// Arrow `Float64`.
    Float64,
    /// Arrow `Utf8`.
    Utf8,
    /// Arrow `Binary` (PNG bytes).
    Binary,
    /// Arrow `FixedSizeList<Float64>` (items nullable as Arrow's default list field; the
    /// writers null a whole list, never an item).
    Float64List(ListLen),
    /// Arrow `List<Utf8>` of any length (e.g. the image paths of a sample).
    Utf8List,
    /// Arrow `List<Int64>` of any length (e.g. byte offsets of supervised spans).
    Int64List,
}

impl fmt::Display for FieldType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FieldType::Bool => f.write_str("bool"),
            FieldType::Int32 => f.write_str("int32"),
            FieldType::Int64 => f.write_str("int64"),
            FieldType::Float64 => f.write_str("float64"),
            FieldType::Utf8 => f.write_str("utf8"),
            FieldType::Binary => f.write_str("binary"),
            FieldType::Utf8List => f.write_str("list<utf8>"),
            FieldType::Int64List => f.write_str("list<int64>"),
            FieldType::Float64List(ListLen::Fixed(n)) => {
                write!(f, "fixed_size_list<float64, {n}>")
            }
            FieldType::Float64List(ListLen::Param(p)) => {
                write!(f, "fixed_size_list<float64, {p}>")
            }
        }
    }
}

impl From<FieldType> for String {
    fn from(t: FieldType) -> String {
        t.to_string()
    }
}

impl TryFrom<String> for FieldType {
    type Error = String;

    fn try_from(s: String) -> std::result::Result<Self, String> {
        Ok(match s.as_str() {
            "bool" => FieldType::Bool,
            "int32" => FieldType::Int32,
            "int64" => FieldType::Int64,
            "float64" => FieldType::Float64,
            "utf8" => FieldType::Utf8,
            "binary" => FieldType::Binary,
            "list<utf8>" => FieldType::Utf8List,
            "list<int64>" => FieldType::Int64List,
            _ => {
                let len = s
                    .strip_prefix("fixed_size_list<float64, ")
                    .and_then(|r| r.strip_suffix('>'))
                    .ok_or_else(|| format!("unknown column type {s:?}"))?;
                FieldType::Float64List(match len.parse::<usize>() {
                    Ok(n) => ListLen::Fixed(n),
                    Err(_) if is_param_name(len) => ListLen::Param(len.to_string()),
                    Err(_) => return Err(format!("bad list length {len:?} in {s:?}")),
                })
            }
        })
    }
}

fn is_param_name(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
        && !s.starts_with(|c: char| c.is_ascii_digit())
}

impl FieldType {
    /// The Arrow type; `None` while a list length is an unbound parameter.
    pub fn to_arrow(&self) -> Option<DataType> {
        Some(match self {
            FieldType::Bool => DataType::Boolean,
            FieldType::Int32 => DataType::Int32,
            FieldType::Int64 => DataType::Int64,
            FieldType::Float64 => DataType::Float64,
            FieldType::Utf8 => DataType::Utf8,
            FieldType::Binary => DataType::Binary,
            FieldType::Utf8List => {
                DataType::List(Arc::new(Field::new_list_field(DataType::Utf8, true)))
            }
            FieldType::Int64List => {
                DataType::List(Arc::new(Field::new_list_field(DataType::Int64, true)))
            }
            FieldType::Float64List(ListLen::Fixed(n)) => DataType::FixedSizeList(
                Arc::new(Field::new_list_field(DataType::Float64, true)),
                i32::try_from(*n).ok()?,
            ),
            FieldType::Float64List(ListLen::Param(_)) => return None,
        })
    }

    /// The type of an Arrow column, if it is one shards use (the list item's name and
    /// nullability are not part of the type).
    pub fn from_arrow(t: &DataType) -> Option<FieldType> {
        Some(match t {
            DataType::Boolean => FieldType::Bool,
            DataType::Int32 => FieldType::Int32,
            DataType::Int64 => FieldType::Int64,
            DataType::Float64 => FieldType::Float64,
            DataType::Utf8 => FieldType::Utf8,
            DataType::Binary => FieldType::Binary,
            DataType::List(item) if item.data_type() == &DataType::Utf8 => FieldType::Utf8List,
            DataType::List(item) if item.data_type() == &DataType::Int64 => FieldType::Int64List,
            DataType::FixedSizeList(item, n) if item.data_type() == &DataType::Float64 => {
                FieldType::Float64List(ListLen::Fixed(usize::try_from(*n).ok()?))
            }
            _ => return None,
        })
    }
}

/// One column of a shard family.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FieldSpec {
    /// Column name.
    pub name: String,
    /// Column type.
    #[serde(rename = "type")]
    pub data_type: FieldType,
    /// Whether the column may hold nulls.
    pub nullable: bool,
    /// Unit (`ns`, `mm`, `rad`, …), stored in the field metadata under [`UNIT_KEY`].
    pub unit: Option<String>,
    /// What the column means.
    pub meaning: String,
}

/// A shard family's schema.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardSchema {
    /// Family name (file metadata `arthrocut.shard`).
    pub family: String,
    /// Schema version (file metadata `arthrocut.schema_version`); bumped on every change.
    pub version: u32,
    /// List-length parameters and what they count; each is the metadata key
    /// `arthrocut.<name>`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub parameters: BTreeMap<String, String>,
    /// Columns, in file order.
    pub fields: Vec<FieldSpec>,
    /// File metadata keys every shard of the family carries.
    pub metadata_keys: Vec<String>,
}

/// One way a file differs from its family's schema.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SchemaProblem {
    /// The spec's column is not in the file.
    MissingField {
        /// Column.
        field: String,
        /// Its specified type.
        expected: String,
    },
    /// The file has a column the spec does not.
    ExtraField {
        /// Column.
        field: String,
        /// Its type in the file.
        found: String,
    },
    /// A column has another type.
    WrongType {
        /// Column.
        field: String,
        /// Specified type.
        expected: String,
        /// Type in the file.
        found: String,
    },
    /// A column's nullability differs.
    WrongNullability {
        /// Column.
        field: String,
        /// Specified nullability.
        expected: bool,
        /// Nullability in the file.
        found: bool,
    },
    /// A column's unit (field metadata `unit`) differs.
    WrongUnit {
        /// Column.
        field: String,
        /// Specified unit.
        expected: Option<String>,
        /// Unit in the file.
        found: Option<String>,
    },
    /// A required metadata key is absent.
    MissingMetadata {
        /// The key.
        key: String,
    },
    /// A metadata value cannot be used (a parameter that is not a number).
    BadMetadata {
        /// The key.
        key: String,
        /// Its value.
        value: String,
        /// Why not.
        why: String,
    },
    /// The file is of another family.
    WrongFamily {
        /// Specified family.
        expected: String,
        /// Family in the file.
        found: String,
    },
    /// The file's schema version differs.
    WrongSchemaVersion {
        /// Specified version.
        expected: u32,
        /// Version in the file (verbatim).
        found: String,
    },
}

impl fmt::Display for SchemaProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let unit = |u: &Option<String>| u.clone().unwrap_or_else(|| "none".into());
        match self {
            SchemaProblem::MissingField { field, expected } => {
                write!(f, "column {field} ({expected}) is missing")
            }
            SchemaProblem::ExtraField { field, found } => {
                write!(f, "column {field} ({found}) is not in the schema")
            }
            SchemaProblem::WrongType {
                field,
                expected,
                found,
            } => write!(f, "column {field}: expected type {expected}, found {found}"),
            SchemaProblem::WrongNullability {
                field,
                expected,
                found,
            } => write!(
                f,
                "column {field}: expected nullable={expected}, found nullable={found}"
            ),
            SchemaProblem::WrongUnit {
                field,
                expected,
                found,
            } => write!(
                f,
                "column {field}: expected unit {}, found {}",
                unit(expected),
                unit(found)
            ),
            SchemaProblem::MissingMetadata { key } => {
                write!(f, "file metadata key {key} is missing")
            }
            SchemaProblem::BadMetadata { key, value, why } => {
                write!(f, "file metadata {key}={value:?}: {why}")
            }
            SchemaProblem::WrongFamily { expected, found } => {
                write!(f, "expected a {expected} shard, found a {found} shard")
            }
            SchemaProblem::WrongSchemaVersion { expected, found } => {
                write!(f, "expected {KEY_SCHEMA_VERSION} {expected}, found {found}")
            }
        }
    }
}

impl ShardSchema {
    /// The spec with list-length parameter `name` set to `value` (and removed from
    /// [`ShardSchema::parameters`]).
    pub fn bind(mut self, name: &str, value: usize) -> ShardSchema {
        for f in &mut self.fields {
            if let FieldType::Float64List(len @ ListLen::Param(_)) = &mut f.data_type
                && matches!(len, ListLen::Param(p) if p == name)
            {
                *len = ListLen::Fixed(value);
            }
        }
        self.parameters.remove(name);
        self
    }

    /// The Arrow schema (units in field metadata, no schema metadata: the shard's identity is
    /// the file metadata). A spec with an unbound parameter is [`Error::Config`].
    pub fn to_arrow(&self) -> Result<Schema> {
        let fields = self
            .fields
            .iter()
            .map(|f| {
                let t = f.data_type.to_arrow().ok_or_else(|| {
                    Error::Config(format!(
                        "{} shard schema: column {} has type {} with an unbound parameter",
                        self.family, f.name, f.data_type
                    ))
                })?;
                let md: HashMap<String, String> = f
                    .unit
                    .iter()
                    .map(|u| (UNIT_KEY.to_string(), u.clone()))
                    .collect();
                Ok(Field::new(&f.name, t, f.nullable).with_metadata(md))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Schema::new(fields))
    }

    /// Pretty JSON with a trailing newline, as committed.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a shard schema serializes") + "\n"
    }

    /// Parses a spec file's text; errors name `path`.
    pub fn from_json(path: &Path, text: &str) -> Result<ShardSchema> {
        serde_json::from_str(text).map_err(|e| Error::invalid(path, format!("shard schema: {e}")))
    }
}

/// Every drift of the file schema `actual` with key-value metadata `kv` from `spec`: missing,
/// extra, retyped, re-nulled or re-united columns; missing metadata keys; another family or
/// schema version. Empty when the file conforms. List-length parameters are bound from `kv`.
pub fn check(
    actual: &Schema,
    kv: &BTreeMap<String, String>,
    spec: &ShardSchema,
) -> Vec<SchemaProblem> {
    let mut problems = Vec::new();
    for key in &spec.metadata_keys {
        if !kv.contains_key(key) {
            problems.push(SchemaProblem::MissingMetadata { key: key.clone() });
        }
    }
    if let Some(found) = kv.get(KEY_SHARD)
        && found != &spec.family
    {
        problems.push(SchemaProblem::WrongFamily {
            expected: spec.family.clone(),
            found: found.clone(),
        });
    }
    if let Some(found) = kv.get(KEY_SCHEMA_VERSION)
        && found.parse::<u32>() != Ok(spec.version)
    {
        problems.push(SchemaProblem::WrongSchemaVersion {
            expected: spec.version,
            found: found.clone(),
        });
    }
    let mut bound = spec.clone();
    for name in spec.parameters.keys() {
        let key = format!("{KEY_PREFIX}{name}");
        match kv.get(&key) {
            // Reported above when the spec lists it; otherwise report here.
            None if spec.metadata_keys.contains(&key) => {}
            None => problems.push(SchemaProblem::MissingMetadata { key }),
            Some(v) => match v.parse::<usize>() {
                Ok(n) => bound = bound.bind(name, n),
                Err(e) => problems.push(SchemaProblem::BadMetadata {
                    key,
                    value: v.clone(),
                    why: format!("not a list length: {e}"),
                }),
            },
        }
    }
    let type_name = |t: &DataType| match FieldType::from_arrow(t) {
        Some(f) => f.to_string(),
        None => t.to_string(),
    };
    for want in &bound.fields {
        let Some(have) = actual.fields().iter().find(|f| f.name() == &want.name) else {
            problems.push(SchemaProblem::MissingField {
                field: want.name.clone(),
                expected: want.data_type.to_string(),
            });
            continue;
        };
        let found = FieldType::from_arrow(have.data_type());
        let same_type = match (&want.data_type, &found) {
            // Unbound (the parameter was missing or bad, reported above): the shape only.
            (FieldType::Float64List(ListLen::Param(_)), Some(FieldType::Float64List(_))) => true,
            (w, Some(f)) => w == f,
            (_, None) => false,
        };
        if !same_type {
            problems.push(SchemaProblem::WrongType {
                field: want.name.clone(),
                expected: want.data_type.to_string(),
                found: type_name(have.data_type()),
            });
        }
        if have.is_nullable() != want.nullable {
            problems.push(SchemaProblem::WrongNullability {
                field: want.name.clone(),
                expected: want.nullable,
                found: have.is_nullable(),
            });
        }
        let unit = have.metadata().get(UNIT_KEY).cloned();
        if unit != want.unit {
            problems.push(SchemaProblem::WrongUnit {
                field: want.name.clone(),
                expected: want.unit.clone(),
                found: unit,
            });
        }
    }
    for have in actual.fields() {
        if !bound.fields.iter().any(|f| &f.name == have.name()) {
            problems.push(SchemaProblem::ExtraField {
                field: have.name().clone(),
                found: type_name(have.data_type()),
            });
        }
    }
    problems
}

/// Every shard family's schema, as committed under `schemas/shards/`.
pub fn shard_schemas() -> Vec<ShardSchema> {
    let mut v = vec![super::timeline_shard::timeline_spec()];
    v.extend(super::token_shards::token_specs());
    v.extend(super::sample_shards::sample_specs());
    v
}

/// Writes `<dir>/<family>.schema.json` for every family (creating `dir`); returns the paths.
pub fn write_shard_schemas(dir: &Path) -> Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(dir).at(dir)?;
    shard_schemas()
        .into_iter()
        .map(|s| {
            let p = dir.join(format!("{}.schema.json", s.family));
            std::fs::write(&p, s.to_json()).at(&p)?;
            Ok(p)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ShardSchema {
        ShardSchema {
            family: "demo".into(),
            version: 2,
            parameters: BTreeMap::from([("joints".into(), "joint count".into())]),
            fields: vec![
                FieldSpec {
                    name: "t_ns".into(),
                    data_type: FieldType::Int64,
                    nullable: false,
                    unit: Some("ns".into()),
                    meaning: "time".into(),
                },
                FieldSpec {
                    name: "q_rad".into(),
                    data_type: FieldType::Float64List(ListLen::Param("joints".into())),
                    nullable: true,
                    unit: Some("rad".into()),
                    meaning: "joints".into(),
                },
                FieldSpec {
                    name: "phase".into(),
                    data_type: FieldType::Utf8,
                    nullable: true,
                    unit: None,
                    meaning: "phase".into(),
                },
            ],
            metadata_keys: vec![
                KEY_SCHEMA_VERSION.into(),
                KEY_SHARD.into(),
                "arthrocut.joints".into(),
            ],
        }
    }

    fn kv() -> BTreeMap<String, String> {
        BTreeMap::from([
            (KEY_SCHEMA_VERSION.into(), "2".into()),
            (KEY_SHARD.into(), "demo".into()),
            ("arthrocut.joints".into(), "6".into()),
        ])
    }

    fn with_field(s: &Schema, i: usize, f: Field) -> Schema {
        let mut fields: Vec<Field> = s.fields().iter().map(|f| f.as_ref().clone()).collect();
        fields[i] = f;
        Schema::new(fields)
    }

    #[test]
    fn a_conforming_schema_has_no_problems_and_round_trips_through_json() {
        let s = spec();
        let arrow = s.clone().bind("joints", 6).to_arrow().unwrap();
        assert_eq!(check(&arrow, &kv(), &s), vec![]);
        assert_eq!(
            arrow.field(1).data_type().to_string(),
            DataType::FixedSizeList(Arc::new(Field::new_list_field(DataType::Float64, true)), 6)
                .to_string()
        );
        assert_eq!(arrow.field(0).metadata()[UNIT_KEY], "ns");
        assert!(arrow.field(2).metadata().is_empty());
        let json = s.to_json();
        assert!(
            json.contains("\"fixed_size_list<float64, joints>\""),
            "{json}"
        );
        assert_eq!(
            ShardSchema::from_json(Path::new("x.json"), &json).unwrap(),
            s
        );
        let e = ShardSchema::from_json(Path::new("x.json"), &json.replace("int64", "int128"))
            .unwrap_err();
        assert!(
            e.to_string().contains("x.json") && e.to_string().contains("int128"),
            "{e}"
        );
        assert!(matches!(s.to_arrow(), Err(Error::Config(_))));
    }

    #[test]
    fn every_kind_of_drift_is_reported() {
        let s = spec();
        let good = s.clone().bind("joints", 6).to_arrow().unwrap();
        let fields: Vec<Field> = good.fields().iter().map(|f| f.as_ref().clone()).collect();

        // Missing and extra columns.
        let dropped = Schema::new(vec![fields[0].clone(), fields[1].clone()]);
        assert_eq!(
            check(&dropped, &kv(), &s),
            vec![SchemaProblem::MissingField {
                field: "phase".into(),
                expected: "utf8".into()
            }]
        );
        let mut more = fields.clone();
        more.push(Field::new("extra", DataType::Float32, true));
        let p = check(&Schema::new(more), &kv(), &s);
        assert_eq!(
            p,
            vec![SchemaProblem::ExtraField {
                field: "extra".into(),
                found: "Float32".into()
            }]
        );
        assert_eq!(
            p[0].to_string(),
            "column extra (Float32) is not in the schema"
        );

        // Wrong type: scalar, and a list of the wrong length (the bound parameter).
        let retyped = with_field(&good, 0, fields[0].clone().with_data_type(DataType::Int32));
        let p = check(&retyped, &kv(), &s);
        assert_eq!(
            p,
            vec![SchemaProblem::WrongType {
                field: "t_ns".into(),
                expected: "int64".into(),
                found: "int32".into()
            }]
        );
        assert_eq!(
            p[0].to_string(),
            "column t_ns: expected type int64, found int32"
        );
        let seven = s.clone().bind("joints", 7).to_arrow().unwrap();
        assert_eq!(
            check(&seven, &kv(), &s),
            vec![SchemaProblem::WrongType {
                field: "q_rad".into(),
                expected: "fixed_size_list<float64, 6>".into(),
                found: "fixed_size_list<float64, 7>".into()
            }]
        );

        // Nullability and unit.
        let renulled = with_field(&good, 0, fields[0].clone().with_nullable(true));
        assert_eq!(
            check(&renulled, &kv(), &s),
            vec![SchemaProblem::WrongNullability {
                field: "t_ns".into(),
                expected: false,
                found: true
            }]
        );
        let reunited = with_field(
            &good,
            1,
            fields[1]
                .clone()
                .with_metadata(HashMap::from([(UNIT_KEY.into(), "deg".into())])),
        );
        let p = check(&reunited, &kv(), &s);
        assert_eq!(
            p,
            vec![SchemaProblem::WrongUnit {
                field: "q_rad".into(),
                expected: Some("rad".into()),
                found: Some("deg".into())
            }]
        );
        assert_eq!(
            p[0].to_string(),
            "column q_rad: expected unit rad, found deg"
        );

        // Metadata: missing key (the parameter too), bad parameter, family, version.
        let mut m = kv();
        m.remove("arthrocut.joints");
        assert_eq!(
            check(&good, &m, &s),
            vec![SchemaProblem::MissingMetadata {
                key: "arthrocut.joints".into()
            }]
        );
        let mut m = kv();
        m.insert("arthrocut.joints".into(), "six".into());
        let p = check(&good, &m, &s);
        assert!(
            matches!(&p[..], [SchemaProblem::BadMetadata { key, value, .. }] if key == "arthrocut.joints" && value == "six"),
            "{p:?}"
        );
        let mut m = kv();
        m.insert(KEY_SHARD.into(), "tokens".into());
        m.insert(KEY_SCHEMA_VERSION.into(), "1".into());
        let p = check(&good, &m, &s);
        assert_eq!(
            p,
            vec![
                SchemaProblem::WrongFamily {
                    expected: "demo".into(),
                    found: "tokens".into()
                },
                SchemaProblem::WrongSchemaVersion {
                    expected: 2,
                    found: "1".into()
                }
            ]
        );
        assert_eq!(
            p[1].to_string(),
            "expected arthrocut.schema_version 2, found 1"
        );

        // Several drifts at once are all reported.
        let p = check(&Schema::new(vec![fields[2].clone()]), &BTreeMap::new(), &s);
        assert_eq!(p.len(), 3 + 2, "{p:?}");
    }

    #[test]
    fn the_committed_shard_schemas_are_current() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas/shards");
        for s in shard_schemas() {
            let path = dir.join(format!("{}.schema.json", s.family));
            let have = std::fs::read_to_string(&path).unwrap_or_default();
            assert!(
                have == s.to_json(),
                "{} is stale: regenerate it with `arthrocut schemas --out schemas/shards`",
                path.display()
            );
        }
    }

    #[test]
    fn docs_shards_md_lists_every_column_as_specified() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/shards.md");
        let doc = std::fs::read_to_string(&path).unwrap();
        for s in shard_schemas() {
            assert!(doc.contains(&format!("## `{}`", s.family)), "{}", s.family);
            for f in s.fields {
                let row = format!(
                    "| `{}` | `{}` | {} | {} | {} |",
                    f.name,
                    f.data_type,
                    if f.nullable { "yes" } else { "no" },
                    f.unit.as_deref().unwrap_or(""),
                    f.meaning
                );
                assert!(
                    doc.contains(&row),
                    "docs/shards.md lacks or differs in: {row}"
                );
            }
        }
    }
}
