//! How rmw_zenoh (the ROS 2 middleware on zenoh, Jazzy and later) names things on zenoh,
//! so that ROS 2 nodes, `ros2 topic` and RViz find Strata's topics with no bridge:
//!
//! - data: `<domain>/<topic without its leading />/<DDS type>/<type hash>`;
//! - liveliness tokens for the graph: `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/
//!   <enclave>/<namespace>/<node>` for a node (kind `NN`), followed by
//!   `/<topic>/<DDS type>/<type hash>/<QoS>` for a publisher (`MP`); every `/` inside a
//!   name becomes `%`, an empty name is `%`;
//! - QoS in a token: `reliability:durability:history,depth:deadline s,ns:lifespan s,ns:
//!   liveliness,lease s,ns`, each field empty where it equals rmw_zenoh's default
//!   (reliable, volatile, keep last, infinite durations, automatic liveliness). The
//!   default depth is rmw_zenoh's own, 42 (`RMW_ZENOH_DEFAULT_HISTORY_DEPTH`), not ROS
//!   2's 10: Strata always writes the depth, as rmw_zenoh does for every depth but 42;
//! - every put carries an attachment: the sequence number (i64 LE), the source timestamp
//!   in ns (i64 LE), the GID length (one byte, 16) and the publisher's 16-byte GID, as
//!   zenoh's serializer writes an (i64, i64, bytes) tuple.
//!
//! Sources: rmw_zenoh's docs/design.md and liveliness_utils.cpp; checked against
//! zenoh-ros2-sdk 0.1.8 (tests/ros2.rs).

use crate::interfaces::{dds_type_name, type_hash, InterfaceError};

/// The liveliness prefix of the ROS 2 graph.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// `/` → `%`; the empty name → `%`.
pub fn mangle(name: &str) -> String {
    if name.is_empty() {
        "%".to_owned()
    } else {
        name.replace('/', "%")
    }
}

/// A publisher's QoS, as far as Strata sets it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub reliable: bool,
    pub transient_local: bool,
    /// Keep-last depth.
    pub depth: u32,
}

impl Qos {
    /// ROS 2's default profile: reliable, volatile, keep last 10.
    pub const DEFAULT: Qos = Qos { reliable: true, transient_local: false, depth: 10 };
    /// robot_state_publisher's `/robot_description`: reliable, transient local, depth 1.
    pub const LATCHED: Qos = Qos { reliable: true, transient_local: true, depth: 1 };
    /// tf2's broadcaster: reliable, volatile, depth 100.
    pub const TF: Qos = Qos { reliable: true, transient_local: false, depth: 100 };

    /// The token form (rmw_zenoh's `qos_to_keyexpr`; rmw enum values: reliable 1,
    /// best effort 2; transient local 1, volatile 2). The depth is always written: an
    /// empty one would read as rmw_zenoh's default, 42.
    pub fn encode(&self) -> String {
        let reliability = if self.reliable { "" } else { "2" };
        let durability = if self.transient_local { "1" } else { "" };
        format!("{reliability}:{durability}:,{}:,:,:,,", self.depth)
    }
}

/// One ROS 2 topic Strata publishes: its name, type and QoS, and the names derived from
/// them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topic {
    /// Fully qualified, e.g. `/joint_states`.
    pub name: String,
    /// `pkg/msg/Name`.
    pub type_name: String,
    pub type_hash: String,
    pub qos: Qos,
}

impl Topic {
    pub fn new(name: &str, type_name: &str, qos: Qos) -> Result<Topic, InterfaceError> {
        Ok(Topic { name: name.to_owned(), type_name: type_name.to_owned(), type_hash: type_hash(type_name)?, qos })
    }

    /// The data key in `domain`.
    pub fn key(&self, domain: u32) -> String {
        format!("{domain}/{}/{}/{}", self.name.trim_start_matches('/'), dds_type_name(&self.type_name), self.type_hash)
    }
}

/// A node in the ROS 2 graph.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    pub domain: u32,
    /// The zenoh session id, as zenoh prints it.
    pub zid: String,
    pub id: u32,
    pub namespace: String,
    pub name: String,
    /// The security enclave; `/` (none).
    pub enclave: String,
}

impl Node {
    fn prefix(&self, entity: u32, kind: &str) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{entity}/{kind}/{}/{}/{}",
            self.domain,
            self.zid,
            self.id,
            mangle(&self.enclave),
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// The node's own token (entity id = node id).
    pub fn token(&self) -> String {
        self.prefix(self.id, "NN")
    }

    /// The token of publisher `entity` of this node on `topic`.
    pub fn publisher_token(&self, entity: u32, topic: &Topic) -> String {
        format!("{}/{}/{}/{}/{}", self.prefix(entity, "MP"), mangle(&topic.name), dds_type_name(&topic.type_name), topic.type_hash, topic.qos.encode())
    }
}

/// A 16-byte GID for an entity: the first 16 bytes of SHA-256 over its liveliness token,
/// so that it is unique per entity and the same for the same token. (rmw_zenoh uses an
/// XXH3-128 of the token; a GID only has to be unique.)
pub fn gid(token: &str) -> [u8; 16] {
    let d = ring::digest::digest(&ring::digest::SHA256, token.as_bytes());
    let mut g = [0u8; 16];
    g.copy_from_slice(&d.as_ref()[..16]);
    g
}

/// Length of [`attachment`]'s output.
pub const ATTACHMENT_LEN: usize = 8 + 8 + 1 + 16;

/// The attachment of a put: sequence number, source timestamp (ns since the Unix epoch),
/// GID (see the module docs).
pub fn attachment(sequence: i64, timestamp_ns: i64, gid: &[u8; 16]) -> Vec<u8> {
    let mut a = Vec::with_capacity(ATTACHMENT_LEN);
    a.extend_from_slice(&sequence.to_le_bytes());
    a.extend_from_slice(&timestamp_ns.to_le_bytes());
    a.push(16);
    a.extend_from_slice(gid);
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node() -> Node {
        Node { domain: 0, zid: "a1b2".into(), id: 0, namespace: "/".into(), name: "strata".into(), enclave: "/".into() }
    }

    #[test]
    fn keys_and_tokens_are_as_rmw_zenoh_writes_them() {
        let t = Topic::new("/joint_states", "sensor_msgs/msg/JointState", Qos::DEFAULT).unwrap();
        assert_eq!(t.key(0), "0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e");
        assert_eq!(node().token(), "@ros2_lv/0/a1b2/0/0/NN/%/%/strata");
        assert_eq!(
            node().publisher_token(3, &t),
            "@ros2_lv/0/a1b2/0/3/MP/%/%/strata/%joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e/::,10:,:,:,,"
        );
        let ns = Node { namespace: "/lab/arm".into(), domain: 7, ..node() };
        assert!(ns.token().starts_with("@ros2_lv/7/a1b2/0/0/NN/%/%lab%arm/strata"));
    }

    #[test]
    fn qos_fields_are_empty_where_default_but_the_depth() {
        assert_eq!(Qos::DEFAULT.encode(), "::,10:,:,:,,");
        assert_eq!(Qos::LATCHED.encode(), ":1:,1:,:,:,,");
        assert_eq!(Qos::TF.encode(), "::,100:,:,:,,");
        assert_eq!(Qos { reliable: false, transient_local: false, depth: 5 }.encode(), "2::,5:,:,:,,");
    }

    #[test]
    fn the_attachment_is_sequence_time_and_gid() {
        let g = gid("token");
        let a = attachment(5, 1_700_000_000_123_456_789, &g);
        assert_eq!(a.len(), ATTACHMENT_LEN);
        assert_eq!(i64::from_le_bytes(a[..8].try_into().unwrap()), 5);
        assert_eq!(i64::from_le_bytes(a[8..16].try_into().unwrap()), 1_700_000_000_123_456_789);
        assert_eq!(a[16], 16);
        assert_eq!(&a[17..], &g);
        assert_ne!(gid("token"), gid("other"));
    }
}
