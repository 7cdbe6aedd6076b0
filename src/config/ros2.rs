//! `[ros2]`: the ROS 2 node's configuration, and ROS 2's rules for the names in it (the node
//! itself is [`crate::ros2`]).

use serde::{Deserialize, Serialize};

/// `[ros2]`: the ROS 2 node (off by default).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Ros2Config {
    pub enabled: bool,
    /// The DDS domain (`ROS_DOMAIN_ID`), 0–232 (default 0).
    pub domain_id: u16,
    /// The node's namespace (default `/`): topics are `NAMESPACE/NODE/…`.
    pub namespace: String,
    /// The node's name (default `fieldpilot`, so topics are `/fieldpilot/…`).
    pub node_name: String,
    /// The world frame's id in every header and in `/tf` (default `world`).
    pub frame_id: String,
    /// History depth of every publisher and subscription (1–1000, default 10).
    pub qos_depth: u16,
    /// Take goals and take-off/land/hover calls from ROS 2 (default false: publish only).
    /// Anyone on the DDS domain can send them — DDS here has no authentication — so a lab
    /// turns them on for a domain only its own computers share.
    pub commands: bool,
    /// How the take-off service's height is chosen: this many metres above the floor
    /// (0.3–10, default 1.0).
    pub takeoff_altitude_m: f64,
    /// The service mapping of the ROS 2 middleware the lab runs: `cyclone` (rmw_cyclonedds,
    /// the default) or `enhanced` (rmw_fastrtps, DDS-RPC's enhanced mapping).
    pub service_mapping: ServiceMapping,
}

/// How services are laid on DDS topics (they differ between middlewares).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ServiceMapping {
    Cyclone,
    Enhanced,
}

impl Default for Ros2Config {
    fn default() -> Self {
        Ros2Config {
            enabled: false,
            domain_id: 0,
            namespace: "/".into(),
            node_name: "fieldpilot".into(),
            frame_id: "world".into(),
            qos_depth: 10,
            commands: false,
            takeoff_altitude_m: 1.0,
            service_mapping: ServiceMapping::Cyclone,
        }
    }
}

impl Ros2Config {
    /// The checks ROS 2 makes of these names (rcl's `rmw_validate_*`), and the ranges.
    /// `Err` is (key, reason).
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        if self.domain_id > 232 {
            return Err(("domain_id", "must be 0 to 232".into()));
        }
        check_token(&self.node_name).map_err(|e| ("node_name", e))?;
        check_namespace(&self.namespace).map_err(|e| ("namespace", e))?;
        check_frame_id(&self.frame_id).map_err(|e| ("frame_id", e))?;
        if !(1..=1000).contains(&self.qos_depth) {
            return Err(("qos_depth", "must be 1 to 1000".into()));
        }
        if !(self.takeoff_altitude_m.is_finite() && (0.3..=10.0).contains(&self.takeoff_altitude_m))
        {
            return Err(("takeoff_altitude_m", "must be 0.3 to 10 m".into()));
        }
        Ok(())
    }

    /// `NAMESPACE/NODE`, the prefix of the node's own topics (`/fieldpilot`).
    pub fn prefix(&self) -> String {
        let ns = self.namespace.trim_end_matches('/');
        format!("{ns}/{}", self.node_name)
    }
}

/// A ROS 2 name token: letters, digits and `_`, not starting with a digit, no `__`.
pub fn check_token(s: &str) -> Result<(), String> {
    let mut c = s.chars();
    match c.next() {
        None => return Err("must not be empty".into()),
        Some(f) if !(f.is_ascii_alphabetic() || f == '_') => {
            return Err(format!("{s:?} must start with a letter or '_'"))
        }
        _ => {}
    }
    if !s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
        return Err(format!("{s:?} may hold only letters, digits and '_'"));
    }
    if s.contains("__") {
        return Err(format!("{s:?} must not hold '__' (reserved by ROS 2)"));
    }
    Ok(())
}

/// A namespace: `/`, or `/` followed by tokens separated by `/` (no trailing `/`).
pub fn check_namespace(s: &str) -> Result<(), String> {
    if s == "/" {
        return Ok(());
    }
    let Some(rest) = s.strip_prefix('/') else {
        return Err(format!("{s:?} must start with '/'"));
    };
    for t in rest.split('/') {
        check_token(t).map_err(|e| format!("namespace {s:?}: {e}"))?;
    }
    Ok(())
}

/// A tf frame id: not empty, no leading `/` (tf2 refuses one), no spaces.
pub fn check_frame_id(s: &str) -> Result<(), String> {
    if s.is_empty() {
        return Err("must not be empty".into());
    }
    if s.starts_with('/') {
        return Err(format!("{s:?} must not start with '/' (tf2 refuses it)"));
    }
    if !s
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '/')
    {
        return Err(format!("{s:?} may hold only letters, digits, '_' and '/'"));
    }
    Ok(())
}

/// A body's name as a ROS 2 name token (topic `bodies/<name>/pose`, tf frame `<name>`): any
/// character a name may not hold becomes `_`, and a leading digit gets `b` before it
/// (`id:3` → `id_3`, `7` → `b7`).
pub fn token_of(name: &str) -> String {
    let mut t: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    while t.contains("__") {
        t = t.replace("__", "_");
    }
    if t.is_empty() || t.starts_with(|c: char| c.is_ascii_digit()) {
        t.insert(0, 'b');
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_checked_as_ros_2_checks_them() {
        assert!(check_token("fieldpilot").is_ok());
        assert!(check_token("drone_1").is_ok());
        assert!(check_token("1drone").is_err());
        assert!(check_token("drone-1").is_err());
        assert!(check_token("a__b").is_err());
        assert!(check_token("").is_err());
        assert!(check_namespace("/").is_ok());
        assert!(check_namespace("/lab/room2").is_ok());
        assert!(check_namespace("lab").is_err());
        assert!(check_namespace("/lab/").is_err());
        assert!(check_namespace("//lab").is_err());
        assert!(check_frame_id("world").is_ok());
        assert!(check_frame_id("/world").is_err());
        assert!(check_frame_id("").is_err());
    }

    #[test]
    fn topics_sit_under_the_node() {
        let mut c = Ros2Config::default();
        assert_eq!(c.prefix(), "/fieldpilot");
        assert!(
            !c.enabled && !c.commands,
            "off, and publishing only, by default"
        );
        c.namespace = "/lab".into();
        assert_eq!(c.prefix(), "/lab/fieldpilot");
        assert!(c.check().is_ok());
        c.qos_depth = 0;
        assert_eq!(c.check().unwrap_err().0, "qos_depth");
    }

    #[test]
    fn the_daemon_configuration_names_the_bad_key() {
        use crate::config::daemon::DaemonConfig;
        let err = |toml: &str| match DaemonConfig::from_toml_str(toml) {
            Ok(_) => panic!("accepted: {toml}"),
            Err(e) => e.to_string(),
        };
        let e = err("[ros2]\nenabled = true\nnamespace = \"lab\"\n");
        assert!(e.starts_with("ros2.namespace: "), "{e}");
        let fleet = "[[vehicles]]\nname = \"drone-1\"\n[[mocap.world.bodies]]\nname = \"drone-1\"\nrole = \"vehicle\"\n";
        let e = err(&format!("[ros2]\nenabled = true\n{fleet}"));
        assert!(e.starts_with("vehicles[0].name: "), "{e}");
        // Off, a vehicle's name need not be a ROS 2 name.
        if let Err(e) = DaemonConfig::from_toml_str(fleet) {
            panic!("{e}");
        }
        let c = DaemonConfig::from_toml_str("[ros2]\nenabled = true\ndomain_id = 7\n").unwrap();
        assert_eq!(
            (c.ros2.domain_id, c.ros2.node_name.as_str()),
            (7, "fieldpilot")
        );
    }

    #[test]
    fn body_names_become_tokens() {
        assert_eq!(token_of("wand"), "wand");
        assert_eq!(token_of("id:3"), "id_3");
        assert_eq!(token_of("7"), "b7");
        assert_eq!(token_of("cf-2 top"), "cf_2_top");
        for n in ["id:3", "7", "a--b", "", "_x"] {
            assert!(check_token(&token_of(n)).is_ok(), "{n}");
        }
    }
}
