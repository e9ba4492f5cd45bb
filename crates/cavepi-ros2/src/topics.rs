//! The topics the nodes publish and read, with their ROS 2 types, and the DDS entities behind
//! them (ros2-client over RustDDS: no ROS install needed).
//!
//! Every topic is reliable, volatile, keep-last 10 (the authors' queue depth). On the DDS wire a
//! topic `/ns/name` is `rt/ns/name` and a type `pkg/Name` is `pkg::msg::dds_::Name_`.

use crate::msg::RosType;
use anyhow::{Context as _, Result};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher, QosProfile, Subscription,
};
use serde::de::DeserializeOwned;
use serde::Serialize;

/// A topic: namespace (`/` for the root) and name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Topic {
    /// `/` or `/down_camera`.
    pub namespace: &'static str,
    /// The base name (no slash).
    pub name: &'static str,
}

impl Topic {
    const fn root(name: &'static str) -> Self {
        Self { namespace: "/", name }
    }

    /// The ROS 2 name, `/name` or `/ns/name`.
    pub fn ros_name(&self) -> String {
        if self.namespace == "/" {
            format!("/{}", self.name)
        } else {
            format!("{}/{}", self.namespace, self.name)
        }
    }

    /// A topic the user names, `/name` or `/ns/.../name` (the strings live for the rest of the
    /// process: a node reads a handful of names once, at start).
    pub fn parse(s: &str) -> Result<Topic> {
        let ok = |part: &str| !part.is_empty() && part.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        let Some(rest) = s.strip_prefix('/') else { anyhow::bail!("topic {s:?}: must start with /") };
        let (ns, name) = match rest.rsplit_once('/') {
            Some((ns, name)) => (format!("/{ns}"), name),
            None => ("/".to_string(), rest),
        };
        if !ok(name) || !(ns == "/" || ns[1..].split('/').all(ok)) {
            anyhow::bail!("topic {s:?}: names are /a/b/c with letters, digits and _");
        }
        let leak = |x: String| -> &'static str { Box::leak(x.into_boxed_str()) };
        Ok(Topic { namespace: leak(ns), name: leak(name.to_string()) })
    }

    /// The DDS topic name, `rt/...`.
    pub fn dds_name(&self) -> String {
        format!("rt{}", self.ros_name())
    }
}

/// The down camera's frames, `sensor_msgs/Image` rgb8, at the camera's rate (perception node).
pub const DOWN_IMAGE: Topic = Topic { namespace: "/down_camera", name: "image_raw" };
/// The front camera's frames, `sensor_msgs/Image` rgb8 (perception node, with `--front-camera`;
/// for a QR reader or an obstacle detector on another node).
pub const FRONT_IMAGE: Topic = Topic { namespace: "/front_camera", name: "image_raw" };
/// The camera frame with the detected mask and line segments drawn, `sensor_msgs/Image` bgr8,
/// once per perceived frame (perception node; the authors' `map`).
pub const MAP: Topic = Topic::root("map");
/// The fitted line segments, `std_msgs/Float32MultiArray`, x1 y1 x2 y2 per line, px (perception).
pub const DETECTED_LINES: Topic = Topic::root("detected_lines");
/// The line pixel nearest the image centre, `geometry_msgs/Point` (u, v, 0) px (perception).
pub const CLOSEST_POINT: Topic = Topic::root("closest_point");
/// The whole observation with its capture stamp, `std_msgs/String` JSON
/// ([`crate::observation::StampedObservation`]); the control node's input.
pub const LINE_OBSERVATION: Topic = Topic::root("line_observation");
/// The planner's heading error psi, deg, `std_msgs/Float32` (control node).
pub const ANGLE: Topic = Topic::root("angle");
/// The planner's direction, `std_msgs/String` `straight` / `turn` / `lost` (control node).
pub const STATE: Topic = Topic::root("state");
/// The planner's next waypoint, `geometry_msgs/Point` (u, v, 0) px (control node).
pub const WAYPOINTS: Topic = Topic::root("waypoints");
/// The autopilot's phase, `std_msgs/String` (`disarmed`, `arming`, `acquire`, `depth_hold`,
/// `follow`) (control node).
pub const PHASE: Topic = Topic::root("phase");
/// Depth from the pressure sensor, m, positive down, `std_msgs/Float32` (control node).
pub const DEPTH_M: Topic = Topic::root("depth_m");
/// Absolute pressure, Pa, `sensor_msgs/FluidPressure` (control node).
pub const PRESSURE: Topic = Topic::root("pressure");
/// The sonar's accepted bottom range, m, `sensor_msgs/Range` (control node).
pub const SONAR: Topic = Topic::root("sonar");
/// Attitude (body FRD relative to NED) and body rates, `sensor_msgs/Imu` (control node).
pub const IMU: Topic = Topic::root("imu");

/// The diver's QR code, `std_msgs/Int32`: 1 arm (lights on), 0 disarm (lights off), anything
/// else keep (the authors' `qr_info`); read by the control node.
pub const QR_INFO: Topic = Topic::root("qr_info");

/// The twin's down camera, `sensor_msgs/Image` rgb8, as `cavepi sitl --ros2` publishes it.
pub const SITL_DOWN_IMAGE: Topic = Topic { namespace: "/sitl/down_camera", name: "image_raw" };
/// The twin's front camera (with `--front-camera-bind`).
pub const SITL_FRONT_IMAGE: Topic = Topic { namespace: "/sitl/front_camera", name: "image_raw" };

/// The twin's ground truth, `std_msgs/String` JSON (`t_s`, `cam_n_m`, `cam_e_m`, `depth_m`,
/// `yaw_deg`, `surge_mps`, `tracking_error_cm`, `line_s_m`, `armed`, `mode`), 10 Hz of twin time.
pub const SITL_TRUTH: Topic = Topic { namespace: "/sitl", name: "truth" };

/// The authors' queue depth.
pub const QUEUE_DEPTH: usize = 10;

/// The QoS of every topic.
pub fn qos() -> QosProfile {
    use ros2_client::qos::{Durability, History, WhenFull};
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: QUEUE_DEPTH })
}

/// A node namespace: `/` (the root) or `/a/b`, checked.
pub fn check_namespace(ns: &str) -> Result<String> {
    if ns == "/" {
        return Ok(String::new());
    }
    Topic::parse(ns)
        .map(|_| ns.to_string())
        .map_err(|_| anyhow::anyhow!("namespace {ns:?}: expected / or /a/b with letters, digits and _"))
}

/// A ROS 2 node on a DDS domain, in a namespace that its topics' names are under.
pub struct RosNode {
    node: Node,
    /// `""` (the root) or `/a/b`.
    namespace: String,
}

impl RosNode {
    /// A node `/name` on `domain_id`, its topics at the root.
    pub fn new(name: &str, domain_id: u16) -> Result<Self> {
        Self::in_namespace(name, domain_id, "/")
    }

    /// A node `NS/name` on `domain_id`; topic `/t` is `NS/t` (`/` is the root).
    pub fn in_namespace(name: &str, domain_id: u16, namespace: &str) -> Result<Self> {
        let namespace = check_namespace(namespace)?;
        let ctx = Context::with_options(ContextOptions::new().domain_id(domain_id))
            .with_context(|| format!("cannot start DDS on domain {domain_id}"))?;
        let ns = if namespace.is_empty() { "/" } else { namespace.as_str() };
        let node = ctx
            .new_node(NodeName::new(ns, name)?, NodeOptions::new().enable_rosout(false))
            .with_context(|| format!("cannot create the ROS 2 node {name}"))?;
        Ok(Self { node, namespace })
    }

    /// `t` under the node's namespace: (namespace, base name).
    pub fn resolve(&self, t: Topic) -> (String, &'static str) {
        (resolve(&self.namespace, t), t.name)
    }

    fn topic<M: RosType>(&self, t: Topic, absolute: bool) -> Result<ros2_client::dds::rustdds::Topic> {
        let (ns, base) = if absolute { (t.namespace.to_string(), t.name) } else { self.resolve(t) };
        let shown = if absolute { t.ros_name() } else { self.full_name(t) };
        let name = Name::new(&ns, base).with_context(|| format!("topic name {shown}"))?;
        self.node
            .create_topic(&name, MessageTypeName::new(M::PACKAGE, M::NAME), &qos())
            .with_context(|| format!("cannot create the topic {shown}"))
    }

    /// A publisher on `t` (under the namespace).
    pub fn publisher<M: RosType + Serialize>(&mut self, t: Topic) -> Result<Publisher<M>> {
        let topic = self.topic::<M>(t, false)?;
        self.node.create_publisher(&topic, None).with_context(|| format!("cannot publish {}", t.ros_name()))
    }

    /// A subscription to `t` (under the namespace).
    pub fn subscription<M: RosType + DeserializeOwned + 'static>(&mut self, t: Topic) -> Result<Subscription<M>> {
        let topic = self.topic::<M>(t, false)?;
        self.node.create_subscription(&topic, None).with_context(|| format!("cannot subscribe to {}", t.ros_name()))
    }

    /// A subscription to `t` as named, whatever the namespace (a topic the user gave in full).
    pub fn subscription_absolute<M: RosType + DeserializeOwned + 'static>(
        &mut self,
        t: Topic,
    ) -> Result<Subscription<M>> {
        let topic = self.topic::<M>(t, true)?;
        self.node.create_subscription(&topic, None).with_context(|| format!("cannot subscribe to {}", t.ros_name()))
    }

    /// Readers discovered on `t` under the namespace (any node, this one's included).
    pub fn subscribers(&self, t: Topic) -> usize {
        self.node.subscription_count(&self.full_name(t))
    }

    /// The full name of `t` under the namespace, for logs.
    pub fn full_name(&self, t: Topic) -> String {
        let (ns, base) = self.resolve(t);
        if ns == "/" {
            format!("/{base}")
        } else {
            format!("{ns}/{base}")
        }
    }
}

/// `t`'s namespace under `prefix` (`""` or `/a/b`).
fn resolve(prefix: &str, t: Topic) -> String {
    match (prefix, t.namespace) {
        ("", ns) => ns.to_string(),
        (p, "/") => p.to_string(),
        (p, ns) => format!("{p}{ns}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn user_topics_parse_to_namespace_and_name() {
        let t = Topic::parse("/sitl/down_camera/image_raw").unwrap();
        assert_eq!((t.namespace, t.name), ("/sitl/down_camera", "image_raw"));
        assert_eq!(t.dds_name(), "rt/sitl/down_camera/image_raw");
        let t = Topic::parse("/image").unwrap();
        assert_eq!((t.namespace, t.name, t.ros_name().as_str()), ("/", "image", "/image"));
        for bad in ["image", "/", "/a//b", "/a/", "/a b", "/a/b-c"] {
            assert!(Topic::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_namespace_prefixes_every_topic() {
        assert_eq!(resolve("", ANGLE), "/");
        assert_eq!(resolve("/auv1", ANGLE), "/auv1");
        assert_eq!(resolve("/auv1", DOWN_IMAGE), "/auv1/down_camera");
        assert_eq!(resolve("/a/b", DOWN_IMAGE), "/a/b/down_camera");
        assert_eq!(check_namespace("/").unwrap(), "");
        assert_eq!(check_namespace("/auv1").unwrap(), "/auv1");
        for bad in ["auv1", "/auv1/", "/a b", ""] {
            assert!(check_namespace(bad).is_err(), "{bad}");
        }
    }
}
