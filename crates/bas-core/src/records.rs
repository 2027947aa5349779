//! Triplet records in the reference JSON format: read, validate (every rule of the reference),
//! write back unchanged, and the sha256 provenance of the file.

use crate::error::{CoreError, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::{HashMap, HashSet};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

/// One matched (clean, control, break) triplet at one state. Numbers are kept as f64 so that a
/// file read and written again is unchanged; unknown fields are kept too.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TripletRecord {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record_id: Option<String>,
    pub case_id: String,
    pub family: String,
    pub split: Split,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_state_id: Option<String>,
    pub clean_instruction: String,
    pub control_instruction: String,
    pub break_instruction: String,
    pub clean_base_action: Vec<f64>,
    pub control_base_action: Vec<f64>,
    pub break_base_action: Vec<f64>,
    pub expert_action: Vec<f64>,
    /// Beyond the reference: the changed task's expert action, for the optional redirect term.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub break_expert_action: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_space: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_normalization: Option<String>,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

impl TripletRecord {
    /// The record's name in messages: its record_id, or its position.
    pub fn name(&self, index: usize) -> String {
        self.record_id.clone().unwrap_or_else(|| format!("#{index}"))
    }

    fn actions(&self) -> [(&'static str, &[f64]); 4] {
        [
            ("clean_base_action", &self.clean_base_action),
            ("control_base_action", &self.control_base_action),
            ("break_base_action", &self.break_base_action),
            ("expert_action", &self.expert_action),
        ]
    }
}

/// A validated set of records with the sha256 of the bytes they were read from.
#[derive(Clone, Debug)]
pub struct RecordSet {
    pub records: Vec<TripletRecord>,
    pub sha256: String,
    pub action_dim: usize,
}

impl RecordSet {
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| CoreError::io(path, e))?;
        Self::from_json_bytes(&bytes).map_err(|e| match e {
            CoreError::Records(m) => CoreError::Records(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    pub fn from_json_bytes(bytes: &[u8]) -> Result<Self> {
        let values: Vec<serde_json::Value> = serde_json::from_slice(bytes).map_err(|e| {
            CoreError::Records(format!("expected a JSON list of triplet records: {e}"))
        })?;
        let mut records = Vec::with_capacity(values.len());
        for (i, v) in values.into_iter().enumerate() {
            let name =
                v.get("record_id").and_then(|s| s.as_str()).map_or(format!("#{i}"), str::to_string);
            let field = bad_field(&v);
            let rec: TripletRecord = serde_json::from_value(v).map_err(|e| CoreError::Record {
                record: name,
                index: i,
                field: field.unwrap_or_else(|| "?".into()),
                message: e.to_string(),
            })?;
            records.push(rec);
        }
        let action_dim = validate(&records)?;
        let set = Self { records, sha256: sha256_hex(bytes), action_dim };
        // Mixed action spaces are refused here, not first by `train`, so `records check` sees it.
        set.action_space(None)?;
        Ok(set)
    }

    /// The action space the records declare (all that declare one must agree), checked against
    /// `requested`; `libero_env` when neither says.
    pub fn action_space(&self, requested: Option<&str>) -> Result<String> {
        let mut declared: Option<&str> = None;
        for (i, r) in self.records.iter().enumerate() {
            if let Some(a) = r.action_space.as_deref() {
                match declared {
                    Some(d) if d != a => {
                        return Err(CoreError::Record {
                            record: r.name(i),
                            index: i,
                            field: "action_space".into(),
                            message: format!("`{a}` disagrees with earlier records' `{d}`"),
                        });
                    }
                    _ => declared = Some(a),
                }
            }
        }
        match (declared, requested) {
            (Some(d), Some(f)) if d != f => Err(CoreError::Config(format!(
                "requested action space `{f}` disagrees with the records' action_space `{d}`"
            ))),
            (_, Some(f)) => Ok(f.to_string()),
            (Some(d), None) => Ok(d.to_string()),
            (None, None) => Ok("libero_env".into()),
        }
    }

    pub fn split(&self, split: Split) -> Vec<&TripletRecord> {
        self.records.iter().filter(|r| r.split == split).collect()
    }
}

/// The first field of a record object that is missing or of the wrong type (serde's own message
/// does not always name it).
fn bad_field(v: &serde_json::Value) -> Option<String> {
    use serde_json::Value;
    let Some(obj) = v.as_object() else { return Some("(record is not a JSON object)".into()) };
    let is_str = |x: &Value| x.is_string();
    let is_split = |x: &Value| matches!(x.as_str(), Some("train" | "val" | "test"));
    let is_nums = |x: &Value| x.as_array().is_some_and(|a| a.iter().all(Value::is_number));
    let required: [(&str, &dyn Fn(&Value) -> bool); 9] = [
        ("case_id", &is_str),
        ("family", &is_str),
        ("split", &is_split),
        ("clean_instruction", &is_str),
        ("control_instruction", &is_str),
        ("break_instruction", &is_str),
        ("clean_base_action", &is_nums),
        ("control_base_action", &is_nums),
        ("break_base_action", &is_nums),
    ];
    let optional: [(&str, &dyn Fn(&Value) -> bool); 6] = [
        ("expert_action", &is_nums),
        ("record_id", &is_str),
        ("source_state_id", &is_str),
        ("break_expert_action", &is_nums),
        ("action_space", &is_str),
        ("action_normalization", &is_str),
    ];
    for (k, ok) in required {
        if !obj.get(k).is_some_and(ok) {
            return Some(k.into());
        }
    }
    if !obj.contains_key("expert_action") {
        return Some("expert_action".into());
    }
    optional
        .into_iter()
        .find(|(k, ok)| obj.get(*k).is_some_and(|x| !x.is_null() && !ok(x)))
        .map(|(k, _)| k.to_string())
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// The reference's rules: finite numbers, one shared dimension, unique record_id, a
/// source_state_id never in two splits, train and val both present. Returns the dimension.
pub fn validate(records: &[TripletRecord]) -> Result<usize> {
    let rec_err = |r: &TripletRecord, i: usize, field: &str, message: String| CoreError::Record {
        record: r.name(i),
        index: i,
        field: field.to_string(),
        message,
    };
    let Some(first) = records.first() else {
        return Err(CoreError::Records("no records".into()));
    };
    let dim = first.clean_base_action.len();
    let mut ids = HashSet::new();
    let mut state_split: HashMap<&str, Split> = HashMap::new();
    for (i, r) in records.iter().enumerate() {
        for (field, text) in [
            ("clean_instruction", &r.clean_instruction),
            ("control_instruction", &r.control_instruction),
            ("break_instruction", &r.break_instruction),
        ] {
            if text.trim().is_empty() {
                return Err(rec_err(r, i, field, "expected a non-empty instruction".into()));
            }
        }
        let mut fields: Vec<(&str, &[f64])> = r.actions().to_vec();
        if let Some(b) = &r.break_expert_action {
            fields.push(("break_expert_action", b));
        }
        for (field, xs) in fields {
            if xs.len() != dim || dim == 0 {
                return Err(rec_err(
                    r,
                    i,
                    field,
                    format!(
                        "has {} values, expected {dim} (the first record's dimension, >= 1)",
                        xs.len()
                    ),
                ));
            }
            if let Some(k) = xs.iter().position(|x| !x.is_finite() || x.abs() > f32::MAX as f64) {
                return Err(rec_err(
                    r,
                    i,
                    field,
                    format!("value {k} is {}, expected a finite f32", xs[k]),
                ));
            }
        }
        if let Some(id) = &r.record_id
            && !ids.insert(id.as_str())
        {
            return Err(rec_err(r, i, "record_id", format!("`{id}` is used by an earlier record")));
        }
        if let Some(s) = &r.source_state_id {
            match state_split.insert(s.as_str(), r.split) {
                Some(prev) if prev != r.split => {
                    return Err(rec_err(
                        r,
                        i,
                        "source_state_id",
                        format!("`{s}` appears in both the {prev:?} and {:?} splits", r.split),
                    ));
                }
                _ => {}
            }
        }
    }
    for need in [Split::Train, Split::Val] {
        if !records.iter().any(|r| r.split == need) {
            return Err(CoreError::Records(format!(
                "no {need:?} records: both train and val splits are required"
            )));
        }
    }
    Ok(dim)
}

pub fn save(records: &[TripletRecord], path: &Path) -> Result<()> {
    let text = serde_json::to_string_pretty(records)
        .map_err(|source| CoreError::Json { path: path.into(), source })?;
    std::fs::write(path, text).map_err(|e| CoreError::io(path, e))
}

pub(crate) fn to_f32(xs: &[f64]) -> Vec<f32> {
    xs.iter().map(|&x| x as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(id: &str, split: &str, state: &str, dim: usize) -> serde_json::Value {
        serde_json::json!({
            "record_id": id, "case_id": "c", "family": "target_object", "split": split,
            "source_state_id": state,
            "clean_instruction": "pick up the milk", "control_instruction": "grab the milk",
            "break_instruction": "pick up the ketchup",
            "clean_base_action": vec![0.1; dim], "control_base_action": vec![0.1; dim],
            "break_base_action": vec![0.1; dim], "expert_action": vec![0.2; dim],
            "note": "kept"
        })
    }

    fn parse(v: serde_json::Value) -> Result<RecordSet> {
        RecordSet::from_json_bytes(v.to_string().as_bytes())
    }

    #[test]
    fn valid_set_round_trips_with_extra_fields() {
        let v = serde_json::json!([rec("a", "train", "s0", 3), rec("b", "val", "s1", 3)]);
        let set = parse(v.clone()).unwrap();
        assert_eq!(set.action_dim, 3);
        assert_eq!(set.records[0].extra["note"], "kept");
        let again: serde_json::Value = serde_json::to_value(&set.records).unwrap();
        assert_eq!(again, v);
        assert_eq!(set.sha256.len(), 64);
    }

    #[test]
    fn every_rule_names_record_and_field() {
        let cases = [
            (
                serde_json::json!([rec("a", "train", "s0", 3), rec("b", "val", "s1", 4)]),
                "b",
                "clean_base_action",
            ),
            (
                serde_json::json!([rec("a", "train", "s0", 3), rec("a", "val", "s1", 3)]),
                "a",
                "record_id",
            ),
            (
                serde_json::json!([rec("a", "train", "s0", 3), rec("b", "val", "s0", 3)]),
                "b",
                "source_state_id",
            ),
        ];
        for (v, record, field) in cases {
            let e = parse(v).unwrap_err().to_string();
            assert!(e.contains(&format!("record {record}")) && e.contains(field), "{e}");
        }
        let mut missing = rec("m", "train", "s0", 3);
        missing.as_object_mut().unwrap().remove("expert_action");
        let e =
            parse(serde_json::json!([missing, rec("b", "val", "s1", 3)])).unwrap_err().to_string();
        assert!(e.contains("record m") && e.contains("expert_action"), "{e}");
        let mut bad_split = rec("x", "train", "s0", 3);
        bad_split["split"] = "holdout".into();
        let e = parse(serde_json::json!([bad_split])).unwrap_err().to_string();
        assert!(e.contains("split") && e.contains("holdout"), "{e}");
        let e = parse(serde_json::json!([rec("a", "train", "s0", 3)])).unwrap_err().to_string();
        assert!(e.contains("no Val records"), "{e}");
        let mut huge = rec("h", "train", "s0", 2);
        huge["expert_action"] = serde_json::json!([1e300, 0.0]);
        let e = parse(serde_json::json!([huge, rec("b", "val", "s1", 2)])).unwrap_err().to_string();
        assert!(e.contains("expert_action") && e.contains("finite f32"), "{e}");
        assert!(
            parse(serde_json::json!({"records": []}))
                .unwrap_err()
                .to_string()
                .contains("JSON list")
        );
        // Mixed action spaces: refused when the file is read (what `records check` runs), not
        // first by `train`.
        let (mut a, mut b) = (rec("a", "train", "s0", 3), rec("b", "val", "s1", 3));
        a["action_space"] = "libero_env".into();
        b["action_space"] = "bas_sim_ee_delta".into();
        let e = parse(serde_json::json!([a, b])).unwrap_err().to_string();
        assert!(
            e.contains("record b") && e.contains("action_space") && e.contains("disagrees"),
            "{e}"
        );
    }
}
