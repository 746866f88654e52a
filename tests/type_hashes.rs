//! REP-2011 type hashes: for every type the node (and `sim drive` / `sim collect --bag`) publishes, subscribes or
//! records, `bag::type_hash::rihs01` on the type's ros2msg text must equal the hash rosidl itself wrote into
//! `share/<pkg>/msg/<Type>.json`: endfuser_msgs and carla_msgs from the prefix launch_scripts/setup_ros.sh builds
//! (ENDFUSER_ROS_MSGS_PREFIX, default target/ros_msgs), the standard ones from the ROS 2 Jazzy wheels in the venv
//! (ENDFUSER_ROS_PREFIX, default .venv). The bags' own definitions (bag/ros2msg_defs.rs) are checked too.
//! Without those prefixes the test fails: run launch_scripts/setup_ros.sh.
use endfuser::bag::type_hash::rihs01;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

// The bag writer's definitions, compiled here as the library compiles them (the module is private there).
#[allow(dead_code)]
use endfuser::bag::ros2msg_defs;

/// Every type on the node's and the simulator bridge's topics and in the bags. The source scan below keeps this
/// list complete.
const TYPES: &[&str] = &[
    "carla_msgs/msg/CarlaEgoVehicleControl",
    "diagnostic_msgs/msg/DiagnosticArray",
    "endfuser_msgs/msg/TrajectoryCandidates",
    "geometry_msgs/msg/PointStamped",
    "geometry_msgs/msg/Twist",
    "lifecycle_msgs/msg/TransitionEvent",
    "nav_msgs/msg/Odometry",
    "nav_msgs/msg/Path",
    "rcl_interfaces/msg/Log",
    "rcl_interfaces/msg/ParameterEvent",
    "rosgraph_msgs/msg/Clock",
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/PointCloud2",
    "std_msgs/msg/Float32",
    "std_msgs/msg/Int8",
    "std_msgs/msg/String",
    "tf2_msgs/msg/TFMessage",
    "visualization_msgs/msg/MarkerArray",
];

/// Published by ros2-client on the node's behalf (`/parameter_events`), so named nowhere in our sources.
const FROM_ROS2_CLIENT: &[&str] = &["rcl_interfaces/msg/ParameterEvent"];

/// Types no PyPI wheel ships (no tf2_msgs wheel exists), with their upstream definition: rosidl hashes these
/// through its own CLI (`rosidl hash`), from the venv.
const NOT_ON_PYPI: &[(&str, &str)] = &[("tf2_msgs/msg/TFMessage", "geometry_msgs/TransformStamped[] transforms\n")];

const OUR_PACKAGES: &[&str] = &["carla_msgs", "endfuser_msgs"];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn prefix(var: &str, default: &str) -> PathBuf {
    let p = std::env::var_os(var).map(PathBuf::from).unwrap_or_else(|| root().join(default));
    assert!(p.join("share").is_dir(), "{var}={}: no share/ there; run launch_scripts/setup_ros.sh", p.display());
    p
}

fn msgs_prefix() -> PathBuf {
    prefix("ENDFUSER_ROS_MSGS_PREFIX", "target/ros_msgs")
}

fn wheels_prefix() -> PathBuf {
    let p = prefix("ENDFUSER_ROS_PREFIX", ".venv");
    assert!(p.join("share/rosidl_generator_type_description").is_dir(), "{}: no ROS 2 wheels; run launch_scripts/setup_ros.sh", p.display());
    p
}

/// `pkg/msg/Type` -> (`pkg`, `Type`).
fn split(ty: &str) -> (&str, &str) {
    let mut it = ty.split('/');
    let (pkg, _, name) = (it.next().unwrap(), it.next().unwrap(), it.next().unwrap());
    (pkg, name)
}

/// The first `type_hashes` entry rosidl wrote into a `<Type>.json`, which is the type's own.
fn rosidl_hash(json: &Path, ty: &str) -> String {
    let text = std::fs::read_to_string(json).unwrap_or_else(|e| panic!("{ty}: {}: {e}; run launch_scripts/setup_ros.sh", json.display()));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{ty}: {}: {e}", json.display()));
    let first = &v["type_hashes"][0];
    assert_eq!(first["type_name"], ty, "{ty}: {} describes another type first", json.display());
    first["hash_string"].as_str().unwrap_or_else(|| panic!("{ty}: no hash_string in {}", json.display())).to_string()
}

/// The .msg of `ty`: ours from the repository's msg/ (what the node is built against), the rest from the wheels.
fn msg_text(ty: &str, wheels: &Path) -> String {
    let (pkg, name) = split(ty);
    if let Some((_, def)) = NOT_ON_PYPI.iter().find(|(t, _)| *t == ty) {
        return def.to_string();
    }
    let dir = if OUR_PACKAGES.contains(&pkg) { root().join("msg").join(pkg).join("msg") } else { wheels.join("share").join(pkg).join("msg") };
    let path = dir.join(format!("{name}.msg"));
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{ty}: {}: {e}", path.display()))
}

const PRIMITIVES: &[&str] = &["bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"];

/// The types a .msg's fields refer to, as `pkg/msg/Type`.
fn referenced(text: &str, pkg: &str) -> Vec<String> {
    let mut out = vec![];
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or_default().trim();
        let Some(spec) = line.split_whitespace().next() else { continue };
        let base = spec.split('[').next().unwrap_or(spec).split("<=").next().unwrap_or(spec);
        if PRIMITIVES.contains(&base) {
            continue;
        }
        out.push(match base.split_once('/') {
            Some((p, t)) => format!("{p}/msg/{t}"),
            None if base == "Header" => "std_msgs/msg/Header".into(),
            None => format!("{pkg}/msg/{base}"),
        });
    }
    out
}

/// The ros2msg text MCAP schemas carry (what rosbags' generate_msgdef writes): the type's .msg, then every type it
/// refers to, directly or not, each after a `====` line and `MSG: pkg/Type`.
fn ros2msg(ty: &str, wheels: &Path) -> String {
    let mut out = msg_text(ty, wheels);
    let mut seen = BTreeSet::from([ty.to_string()]);
    let mut todo = referenced(&out, split(ty).0);
    while let Some(dep) = todo.pop() {
        if !seen.insert(dep.clone()) {
            continue;
        }
        let text = msg_text(&dep, wheels);
        let (pkg, name) = split(&dep);
        out += &format!("{}\nMSG: {pkg}/{name}\n{text}", "=".repeat(80));
        if !out.ends_with('\n') {
            out.push('\n');
        }
        todo.extend(referenced(&text, pkg));
    }
    out
}

/// rosidl's hashes of the NOT_ON_PYPI types, through `rosidl hash` against the wheels' interface files.
fn rosidl_cli_hashes(wheels: &Path) -> BTreeMap<String, String> {
    let dir = tempfile::tempdir().unwrap();
    let mut out = BTreeMap::new();
    for (ty, def) in NOT_ON_PYPI {
        let (pkg, name) = split(ty);
        let src = dir.path().join("src");
        std::fs::create_dir_all(src.join(pkg).join("msg")).unwrap();
        std::fs::write(src.join(pkg).join("msg").join(format!("{name}.msg")), def).unwrap();
        let mut cmd = std::process::Command::new(wheels.join("bin/rosidl"));
        cmd.arg("hash").arg(pkg).arg(format!("{}:msg/{name}.msg", src.join(pkg).display())).arg("-o").arg(dir.path().join("out").join(pkg));
        // rosidl reads the referenced types' descriptions from their packages' share folders: every package the
        // definition reaches, directly or not.
        let mut packages = BTreeSet::new();
        let mut todo = referenced(def, pkg);
        while let Some(dep) = todo.pop() {
            let (p, _) = split(&dep);
            if p != pkg && packages.insert(p.to_string()) {
                for e in std::fs::read_dir(wheels.join("share").join(p).join("msg")).unwrap_or_else(|e| panic!("{ty}: {p} not in the wheels: {e}")) {
                    let path = e.unwrap().path();
                    if path.extension().is_some_and(|x| x == "msg") {
                        todo.extend(referenced(&std::fs::read_to_string(&path).unwrap(), p));
                    }
                }
            }
        }
        for p in &packages {
            cmd.arg("-I").arg(wheels.join("share").join(p));
        }
        let run = cmd.env("AMENT_PREFIX_PATH", wheels).output().unwrap_or_else(|e| panic!("{ty}: running {}: {e}", wheels.join("bin/rosidl").display()));
        assert!(run.status.success(), "{ty}: rosidl hash failed: {}", String::from_utf8_lossy(&run.stderr));
        out.insert(ty.to_string(), rosidl_hash(&dir.path().join("out").join(pkg).join("msg").join(format!("{name}.json")), ty));
    }
    out
}

#[test]
fn rust_type_hashes_equal_rosidl_for_every_type_the_node_uses() {
    let (ours, wheels) = (msgs_prefix(), wheels_prefix());
    let cli = rosidl_cli_hashes(&wheels);
    let mut failures = vec![];
    for ty in TYPES {
        let (pkg, name) = split(ty);
        let expected = match cli.get(*ty) {
            Some(h) => h.clone(),
            None => {
                let prefix = if OUR_PACKAGES.contains(&pkg) { &ours } else { &wheels };
                rosidl_hash(&prefix.join("share").join(pkg).join("msg").join(format!("{name}.json")), ty)
            }
        };
        let def = ros2msg(ty, &wheels);
        match rihs01(ty, &def) {
            Ok(h) if h == expected => {}
            Ok(h) => failures.push(format!("{ty}: ours {h}, rosidl {expected}")),
            Err(e) => failures.push(format!("{ty}: {e}")),
        }
        // What the bags record for this type: the definition they carry must hash the same.
        if let Some((_, bag_def)) = ros2msg_defs::DEFS.iter().find(|(n, _)| n == ty) {
            match rihs01(ty, bag_def) {
                Ok(h) if h == expected => {}
                Ok(h) => failures.push(format!("{ty}: bag definition (ros2msg_defs.rs) hashes to {h}, rosidl {expected}")),
                Err(e) => failures.push(format!("{ty}: bag definition: {e}")),
            }
        }
    }
    assert!(failures.is_empty(), "type hashes differ from rosidl's (a stale prefix? rerun launch_scripts/setup_ros.sh):\n{}", failures.join("\n"));
}

#[test]
fn bag_definitions_are_all_in_the_type_list() {
    for (ty, _) in ros2msg_defs::DEFS {
        assert!(TYPES.contains(ty), "{ty}: recorded in bags but not in TYPES here");
    }
}

/// String literals of a Rust source, up to its `#[cfg(test)]` module.
fn literals(src: &str) -> Vec<(usize, usize, String)> {
    let src = src.split("#[cfg(test)]").next().unwrap_or(src);
    let (b, mut out, mut i) = (src.as_bytes(), vec![], 0);
    while i < b.len() {
        match b[i] {
            b'/' if b.get(i + 1) == Some(&b'/') => i = src[i..].find('\n').map_or(b.len(), |n| i + n),
            // Char literals, so that '"' opens no string: 'x' and '\x'.
            b'\'' if b.get(i + 2) == Some(&b'\'') => i += 3,
            b'\'' if b.get(i + 1) == Some(&b'\\') && b.get(i + 3) == Some(&b'\'') => i += 4,
            b'"' => {
                let start = i;
                i += 1;
                while i < b.len() && b[i] != b'"' {
                    i += if b[i] == b'\\' { 2 } else { 1 };
                }
                out.push((start, i + 1, src[start + 1..i].to_string()));
                i += 1;
            }
            _ => i += 1,
        }
    }
    out
}

fn is_package(s: &str) -> bool {
    (s.ends_with("_msgs") || s.ends_with("_interfaces")) && s.bytes().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == b'_')
}

fn is_type_name(s: &str) -> bool {
    s.starts_with(|c: char| c.is_ascii_uppercase()) && s.bytes().all(|c| c.is_ascii_alphanumeric())
}

/// Every message type our sources name: `"pkg", "Type"` (topic helpers, MessageTypeName::new) and `"pkg/msg/Type"`.
fn types_in_sources() -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    let mut todo = vec![root().join("src")];
    while let Some(dir) = todo.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                todo.push(p);
                continue;
            }
            // type_hash.rs names std_msgs/Header as the ros2msg shorthand `Header` stands for, not as a topic type.
            if p.extension().is_none_or(|x| x != "rs") || p.ends_with("src/bag/type_hash.rs") {
                continue;
            }
            let src = std::fs::read_to_string(&p).unwrap();
            let lits = literals(&src);
            for (k, (_, end, s)) in lits.iter().enumerate() {
                if let [pkg, "msg", ty] = s.split('/').collect::<Vec<_>>()[..] {
                    if is_package(pkg) && is_type_name(ty) {
                        found.insert(s.clone());
                    }
                }
                if let Some((start2, _, next)) = lits.get(k + 1) {
                    if is_package(s) && is_type_name(next) && src[*end..*start2].trim() == "," {
                        found.insert(format!("{s}/msg/{next}"));
                    }
                }
            }
        }
    }
    found
}

#[test]
fn type_list_is_every_type_the_sources_name() {
    let found = types_in_sources();
    println!("types named in src/: {found:?}");
    // The scan must see the node's own topics, or it proves nothing.
    for t in ["endfuser_msgs/msg/TrajectoryCandidates", "carla_msgs/msg/CarlaEgoVehicleControl", "rcl_interfaces/msg/Log", "sensor_msgs/msg/Image"] {
        assert!(found.contains(t), "the source scan missed {t}");
    }
    for t in &found {
        assert!(TYPES.contains(&t.as_str()), "{t} is named in src/ but not in TYPES here: add it");
    }
    for t in TYPES {
        assert!(found.contains(*t) || FROM_ROS2_CLIENT.contains(t), "{t} is in TYPES but src/ names it nowhere");
    }
}
