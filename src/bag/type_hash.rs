//! REP-2011 type hashes (`RIHS01_<sha256>`), as ROS 2 Jazzy and later put them in rosbag2 metadata and endpoint
//! USER_DATA: the SHA-256 of the type description (the type's fields and every type it refers to, sorted by name,
//! default values and constants left out) written as rosidl writes it in JSON.
//!
//! Definitions come in the `ros2msg` text MCAP schemas use: the type's .msg, then each referenced type after a
//! `====` line and `MSG: pkg/Type`. (rustdds 0.15 writes no endpoint USER_DATA, so the node cannot announce its
//! types' hashes in discovery; rosbag2 metadata carries them.)
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TypeHashError {
    #[error("{ty}: line `{line}` is not a field")]
    Line { ty: String, line: String },
    #[error("{ty}: refers to {missing}, which the definition does not include")]
    Missing { ty: String, missing: String },
}

/// type_description_interfaces/FieldType ids of the .msg primitives.
fn primitive_id(t: &str) -> Option<u8> {
    Some(match t {
        "int8" => 2,
        "uint8" | "char" => 3,
        "int16" => 4,
        "uint16" => 5,
        "int32" => 6,
        "uint32" => 7,
        "int64" => 8,
        "uint64" => 9,
        "float32" => 10,
        "float64" => 11,
        "bool" => 15,
        "byte" => 16,
        "string" => 17,
        "wstring" => 18,
        _ => return None,
    })
}

#[derive(Debug, Clone, PartialEq)]
struct FieldType {
    type_id: u8,
    capacity: u64,
    string_capacity: u64,
    nested: String,
}

/// `pkg/Type` or `Type` (in `pkg`, or std_msgs' Header) as `pkg/msg/Type`.
fn full_name(t: &str, pkg: &str) -> String {
    match t.split_once('/') {
        Some((p, ty)) => format!("{p}/msg/{}", ty.rsplit('/').next().unwrap_or(ty)),
        None if t == "Header" => "std_msgs/msg/Header".into(),
        None => format!("{pkg}/msg/{t}"),
    }
}

fn parse_type(spec: &str, pkg: &str) -> FieldType {
    // The array suffix: [] (unbounded sequence, +144), [<=N] (bounded sequence, +96), [N] (array, +48).
    let (base, offset, capacity) = match spec.find('[') {
        Some(i) => {
            let inner = spec[i + 1..].trim_end_matches(']');
            match inner.strip_prefix("<=") {
                Some(n) => (&spec[..i], 96, n.parse().unwrap_or(0)),
                None if inner.is_empty() => (&spec[..i], 144, 0),
                None => (&spec[..i], 48, inner.parse().unwrap_or(0)),
            }
        }
        None => (spec, 0, 0),
    };
    let (base, string_capacity) = match base.split_once("<=") {
        Some((b, n)) => (b, n.parse().unwrap_or(0)),
        None => (base, 0),
    };
    let (id, nested) = match primitive_id(base) {
        // Bounded strings: BOUNDED_STRING (21) / BOUNDED_WSTRING (22).
        Some(17) if string_capacity > 0 => (21, String::new()),
        Some(18) if string_capacity > 0 => (22, String::new()),
        Some(id) => (id, String::new()),
        None => (1, full_name(base, pkg)),
    };
    FieldType { type_id: id + offset, capacity, string_capacity, nested }
}

/// Each type's fields (name, type) from a `ros2msg` text whose first section is `type_name`.
fn parse(type_name: &str, text: &str) -> Result<BTreeMap<String, Vec<(String, FieldType)>>, TypeHashError> {
    let mut types = BTreeMap::new();
    let mut current = type_name.to_string();
    let mut fields = vec![];
    for raw in text.lines() {
        if raw.starts_with("====") {
            types.insert(std::mem::take(&mut current), std::mem::take(&mut fields));
            continue;
        }
        if let Some(name) = raw.strip_prefix("MSG: ") {
            let pkg = name.split('/').next().unwrap_or_default().to_string();
            current = full_name(name.trim(), &pkg);
            continue;
        }
        let line = raw.split('#').next().unwrap_or_default().trim();
        if line.is_empty() {
            continue;
        }
        let mut parts = line.split_whitespace();
        let (Some(spec), Some(name)) = (parts.next(), parts.next()) else {
            return Err(TypeHashError::Line { ty: current.clone(), line: line.into() });
        };
        // Constants (`uint8 INT8=1`) are not part of the description.
        if name.contains('=') || parts.next().is_some_and(|p| p.starts_with('=')) {
            continue;
        }
        let pkg = current.split('/').next().unwrap_or_default().to_string();
        fields.push((name.to_string(), parse_type(spec, &pkg)));
    }
    types.insert(current, fields);
    // An empty structure carries one uint8, as rosidl gives it.
    for f in types.values_mut() {
        if f.is_empty() {
            f.push(("structure_needs_at_least_one_member".into(), FieldType { type_id: 3, capacity: 0, string_capacity: 0, nested: String::new() }));
        }
    }
    Ok(types)
}

fn json_str(s: &str) -> String {
    serde_json::to_string(s).expect("a string serialises")
}

fn individual(name: &str, fields: &[(String, FieldType)]) -> String {
    let f: Vec<String> = fields
        .iter()
        .map(|(n, t)| {
            format!(
                "{{\"name\": {}, \"type\": {{\"type_id\": {}, \"capacity\": {}, \"string_capacity\": {}, \"nested_type_name\": {}}}}}",
                json_str(n),
                t.type_id,
                t.capacity,
                t.string_capacity,
                json_str(&t.nested)
            )
        })
        .collect();
    format!("{{\"type_name\": {}, \"fields\": [{}]}}", json_str(name), f.join(", "))
}

/// The RIHS01 hash of `type_name` (`pkg/msg/Type`) from its `ros2msg` definition.
pub fn rihs01(type_name: &str, ros2msg: &str) -> Result<String, TypeHashError> {
    let types = parse(type_name, ros2msg)?;
    // Every type reachable from the top one, once, sorted by name.
    let mut refs = std::collections::BTreeSet::new();
    let mut todo = vec![type_name.to_string()];
    while let Some(t) = todo.pop() {
        let fields = types.get(&t).ok_or_else(|| TypeHashError::Missing { ty: type_name.into(), missing: t.clone() })?;
        for (_, f) in fields {
            if !f.nested.is_empty() && refs.insert(f.nested.clone()) {
                todo.push(f.nested.clone());
            }
        }
    }
    let referenced: Vec<String> = refs.iter().map(|r| individual(r, &types[r])).collect();
    let json = format!("{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}", individual(type_name, &types[type_name]), referenced.join(", "));
    Ok(format!("RIHS01_{}", hex(&Sha256::digest(json.as_bytes()))))
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn field_types_map_to_rosidl_ids() {
        let t = |s: &str| parse_type(s, "geometry_msgs");
        assert_eq!((t("float64").type_id, t("float64[36]").type_id, t("float64[36]").capacity), (11, 59, 36));
        assert_eq!((t("uint8[]").type_id, t("int32[<=5]").type_id, t("int32[<=5]").capacity), (147, 102, 5));
        assert_eq!((t("string<=10").type_id, t("string<=10").string_capacity, t("string<=10[3]").type_id), (21, 10, 69));
        assert_eq!(t("Point"), FieldType { type_id: 1, capacity: 0, string_capacity: 0, nested: "geometry_msgs/msg/Point".into() });
        assert_eq!(t("std_msgs/Header[]").nested, "std_msgs/msg/Header");
        assert_eq!(t("std_msgs/Header[]").type_id, 145);
        // Constants and comments are left out; a missing referenced type is an error naming it.
        let p = parse("x/msg/A", "uint8 K=1 # a constant\nstring s  # comment\n").unwrap();
        assert_eq!(p["x/msg/A"].len(), 1);
        assert!(matches!(rihs01("x/msg/A", "x/B b\n"), Err(TypeHashError::Missing { .. })));
        assert!(rihs01("x/msg/A", "float32 data\n").unwrap().starts_with("RIHS01_"));
    }
}
