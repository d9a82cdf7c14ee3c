//! The ROS 2 message types Strata publishes, from their definitions in schemas/ros2/
//! (the one place they are written), and what is derived from them: the RIHS01 type
//! hash that rmw_zenoh puts in every key (REP 2011: SHA-256 over the type description,
//! as rosidl_generator_type_description computes it), and the `ros2msg` schema text an
//! MCAP file carries for Foxglove and rosbag2.

use std::collections::BTreeMap;
use std::fmt;

/// One message definition: the full type name (`pkg/msg/Name`) and its .msg text.
#[derive(Debug, Clone, Copy)]
pub struct Interface {
    pub name: &'static str,
    pub text: &'static str,
}

macro_rules! interface {
    ($pkg:literal, $name:literal) => {
        Interface { name: concat!($pkg, "/msg/", $name), text: include_str!(concat!("../../../schemas/ros2/", $pkg, "/msg/", $name, ".msg")) }
    };
}

/// Every definition in schemas/ros2/.
pub const INTERFACES: &[Interface] = &[
    interface!("builtin_interfaces", "Time"),
    interface!("std_msgs", "Header"),
    interface!("std_msgs", "String"),
    interface!("sensor_msgs", "JointState"),
    interface!("geometry_msgs", "Vector3"),
    interface!("geometry_msgs", "Quaternion"),
    interface!("geometry_msgs", "Transform"),
    interface!("geometry_msgs", "TransformStamped"),
    interface!("geometry_msgs", "Wrench"),
    interface!("geometry_msgs", "WrenchStamped"),
    interface!("tf2_msgs", "TFMessage"),
    interface!("diagnostic_msgs", "KeyValue"),
    interface!("diagnostic_msgs", "DiagnosticStatus"),
    interface!("diagnostic_msgs", "DiagnosticArray"),
];

/// Why a type description could not be made.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InterfaceError {
    /// No definition of this type in schemas/ros2/.
    Unknown(String),
    /// A line of a definition that does not parse.
    BadLine { interface: String, line: usize, text: String },
}

impl fmt::Display for InterfaceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            InterfaceError::Unknown(t) => write!(f, "no definition of {t} in schemas/ros2/"),
            InterfaceError::BadLine { interface, line, text } => write!(f, "schemas/ros2/{interface}.msg:{line}: cannot parse '{text}'"),
        }
    }
}

impl std::error::Error for InterfaceError {}

/// The .msg text of a type.
pub fn definition(name: &str) -> Result<&'static Interface, InterfaceError> {
    INTERFACES.iter().find(|i| i.name == name).ok_or_else(|| InterfaceError::Unknown(name.to_owned()))
}

/// A field's type as type_description_interfaces/FieldType describes it.
#[derive(Debug, Clone, PartialEq, Eq)]
struct FieldType {
    type_id: u8,
    capacity: u64,
    string_capacity: u64,
    nested_type_name: String,
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct Field {
    name: String,
    ty: FieldType,
}

/// FieldType ids of the primitive .msg types (type_description_interfaces/msg/FieldType;
/// `char` is uint8 and `byte` is octet in ROS 2 .msg files).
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

const NESTED: u8 = 1;
const BOUNDED_STRING: u8 = 21;
const BOUNDED_WSTRING: u8 = 22;
/// Offsets of the array kinds from the element's id.
const ARRAY: u8 = 48;
const BOUNDED_SEQUENCE: u8 = 96;
const UNBOUNDED_SEQUENCE: u8 = 144;

/// The fields of a definition; constants (`byte OK=0`) and default values are not part of
/// a type description.
fn fields(interface: &Interface) -> Result<Vec<Field>, InterfaceError> {
    let package = interface.name.split('/').next().unwrap_or_default();
    let mut out = Vec::new();
    for (i, raw) in interface.text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or_default().trim();
        if line.is_empty() || line.contains('=') && !line.split_whitespace().next().unwrap_or_default().contains("<=") {
            continue;
        }
        let bad = || InterfaceError::BadLine { interface: interface.name.to_owned(), line: i + 1, text: raw.to_owned() };
        let mut words = line.split_whitespace();
        let (Some(ty), Some(name)) = (words.next(), words.next()) else { return Err(bad()) };
        // type[], type[N], type[<=N]; string<=N.
        let (base, array) = match ty.find('[') {
            Some(at) => (&ty[..at], Some(ty[at + 1..].strip_suffix(']').ok_or_else(bad)?)),
            None => (ty, None),
        };
        let (base, string_capacity) = match base.split_once("<=") {
            Some((b, n)) => (b, n.parse::<u64>().map_err(|_| bad())?),
            None => (base, 0),
        };
        let (mut type_id, nested_type_name) = match primitive_id(base) {
            Some(17) if string_capacity > 0 => (BOUNDED_STRING, String::new()),
            Some(18) if string_capacity > 0 => (BOUNDED_WSTRING, String::new()),
            Some(id) => (id, String::new()),
            None => match base.split_once('/') {
                Some((pkg, name)) => (NESTED, format!("{pkg}/msg/{name}")),
                None => (NESTED, format!("{package}/msg/{base}")),
            },
        };
        let mut capacity = 0;
        match array {
            None => {}
            Some("") => type_id += UNBOUNDED_SEQUENCE,
            Some(n) => match n.strip_prefix("<=") {
                Some(n) => {
                    type_id += BOUNDED_SEQUENCE;
                    capacity = n.parse().map_err(|_| bad())?;
                }
                None => {
                    type_id += ARRAY;
                    capacity = n.parse().map_err(|_| bad())?;
                }
            },
        }
        out.push(Field { name: name.to_owned(), ty: FieldType { type_id, capacity, string_capacity, nested_type_name } });
    }
    Ok(out)
}

/// Every type `name` refers to, directly or not, with its fields; sorted by name.
fn referenced(name: &str) -> Result<BTreeMap<String, Vec<Field>>, InterfaceError> {
    let mut out = BTreeMap::new();
    let mut queue: Vec<String> = fields(definition(name)?)?
        .into_iter()
        .map(|f| f.ty.nested_type_name)
        .filter(|n| !n.is_empty())
        .collect();
    while let Some(t) = queue.pop() {
        if out.contains_key(&t) {
            continue;
        }
        let f = fields(definition(&t)?)?;
        queue.extend(f.iter().map(|f| f.ty.nested_type_name.clone()).filter(|n| !n.is_empty()));
        out.insert(t, f);
    }
    Ok(out)
}

fn json_string(s: &str) -> String {
    serde_json::Value::String(s.to_owned()).to_string()
}

/// One type description in the hashed form: the keys in rosidl's order, separators
/// `", "` and `": "` (Python's json.dumps with those separators), no default values.
fn description_json(name: &str, fields: &[Field]) -> String {
    let fields: Vec<String> = fields
        .iter()
        .map(|f| {
            format!(
                "{{\"name\": {}, \"type\": {{\"type_id\": {}, \"capacity\": {}, \"string_capacity\": {}, \"nested_type_name\": {}}}}}",
                json_string(&f.name),
                f.ty.type_id,
                f.ty.capacity,
                f.ty.string_capacity,
                json_string(&f.ty.nested_type_name)
            )
        })
        .collect();
    format!("{{\"type_name\": {}, \"fields\": [{}]}}", json_string(name), fields.join(", "))
}

/// The text the RIHS01 hash is taken over (REP 2011): the type's description and those
/// of every type it refers to, sorted by name.
pub fn hashable_description(name: &str) -> Result<String, InterfaceError> {
    let main = description_json(name, &fields(definition(name)?)?);
    let refs: Vec<String> = referenced(name)?.iter().map(|(n, f)| description_json(n, f)).collect();
    Ok(format!("{{\"type_description\": {main}, \"referenced_type_descriptions\": [{}]}}", refs.join(", ")))
}

/// `RIHS01_<sha256 hex>`: the type hash of a message type, as rmw_zenoh puts it in keys and
/// liveliness tokens.
pub fn type_hash(name: &str) -> Result<String, InterfaceError> {
    let digest = ring::digest::digest(&ring::digest::SHA256, hashable_description(name)?.as_bytes());
    let hex: String = digest.as_ref().iter().map(|b| format!("{b:02x}")).collect();
    Ok(format!("RIHS01_{hex}"))
}

/// The `ros2msg` schema of a type as rosbag2 and Foxglove read it: the type's own
/// definition, then each type it refers to after a line of 80 `=` and `MSG: pkg/Name`.
pub fn ros2msg_schema(name: &str) -> Result<String, InterfaceError> {
    let mut text = definition(name)?.text.trim_end().to_owned();
    for t in referenced(name)?.keys() {
        let short = t.replacen("/msg/", "/", 1);
        text.push_str(&format!("\n{}\nMSG: {short}\n{}", "=".repeat(80), definition(t)?.text.trim_end()));
    }
    text.push('\n');
    Ok(text)
}

/// `sensor_msgs::msg::dds_::JointState_`: the DDS type name rmw_zenoh uses in keys.
pub fn dds_type_name(name: &str) -> String {
    let mut parts: Vec<&str> = name.split('/').collect();
    let last = parts.pop().unwrap_or_default();
    format!("{}::dds_::{last}_", parts.join("::"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The hashes rosbags 0.11.9 computes from its own ROS 2 Jazzy definitions
    /// (`get_typestore(Stores.ROS2_JAZZY).hash_rihs01(name)`; Kilted's, Lyrical's and the latest
    /// store's are the same); JointState's is also what zenoh-ros2-sdk 0.1.8 computes.
    #[test]
    fn type_hashes_equal_those_of_ros2_jazzy() {
        for (name, hash) in [
            ("sensor_msgs/msg/JointState", "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"),
            ("geometry_msgs/msg/WrenchStamped", "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77"),
            ("tf2_msgs/msg/TFMessage", "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"),
            ("std_msgs/msg/String", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
            ("diagnostic_msgs/msg/DiagnosticArray", "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e"),
        ] {
            assert_eq!(type_hash(name).unwrap(), hash, "{name}");
        }
    }

    #[test]
    fn constants_and_defaults_are_not_fields() {
        let status = fields(definition("diagnostic_msgs/msg/DiagnosticStatus").unwrap()).unwrap();
        let names: Vec<&str> = status.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["level", "name", "message", "hardware_id", "values"]);
        assert_eq!(status[0].ty.type_id, 16);
        assert_eq!(status[4].ty, FieldType { type_id: 1 + 144, capacity: 0, string_capacity: 0, nested_type_name: "diagnostic_msgs/msg/KeyValue".into() });
        let q = fields(definition("geometry_msgs/msg/Quaternion").unwrap()).unwrap();
        assert_eq!(q.len(), 4);
    }

    #[test]
    fn the_mcap_schema_carries_every_referenced_definition() {
        let s = ros2msg_schema("tf2_msgs/msg/TFMessage").unwrap();
        assert!(s.starts_with("geometry_msgs/TransformStamped[] transforms\n"));
        for t in [
            "builtin_interfaces/Time",
            "std_msgs/Header",
            "geometry_msgs/TransformStamped",
            "geometry_msgs/Transform",
            "geometry_msgs/Vector3",
            "geometry_msgs/Quaternion",
        ] {
            assert_eq!(s.matches(&format!("\nMSG: {t}\n")).count(), 1, "{t} in\n{s}");
        }
    }

    #[test]
    fn dds_names_are_as_rmw_zenoh_writes_them() {
        assert_eq!(dds_type_name("sensor_msgs/msg/JointState"), "sensor_msgs::msg::dds_::JointState_");
    }

    #[test]
    fn an_unknown_type_is_named() {
        assert_eq!(type_hash("nav_msgs/msg/Odometry").unwrap_err().to_string(), "no definition of nav_msgs/msg/Odometry in schemas/ros2/");
    }
}
