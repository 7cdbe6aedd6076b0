//! PURE What a connected mocap source's session decided between its raw messages, recorded on
//! `/mocap/KIND/session` so that `fieldpilot replay` decodes the raw bytes as the source did:
//! where a connection (a TCP session to QTM or to a VRPN server) began, and QTM's body names,
//! which come over its TCP control connection rather than with the frames.

use serde::{Deserialize, Serialize};

/// The JSON schema of `/mocap/KIND/session` (`fieldpilot.MocapSession`).
pub const SESSION_SCHEMA: &str = r#"{"type":"object","properties":{"event":{"type":"string","enum":["connected","names","awaiting_names"]},"names":{"type":["array","null"],"items":{"type":"string"}}},"required":["event"]}"#;

/// One event of a source's session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case", deny_unknown_fields)]
pub enum SessionEvent {
    /// A new connection to the server; its first bytes follow. QTM's names are the ones its
    /// `GetParameters 6D` answered when the connection opened (`None` for VRPN, whose trackers
    /// are described in the stream itself).
    Connected { names: Option<Vec<String>> },
    /// QTM sent new 6D parameters: the bodies' names in index order; frames are taken again.
    Names { names: Vec<String> },
    /// QTM said its measurement restarted: no frame is taken until new names are in.
    AwaitingNames,
}

impl SessionEvent {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }

    /// A recorded event; the error says what is wrong with it.
    pub fn from_json(data: &[u8]) -> Result<SessionEvent, String> {
        serde_json::from_slice(data).map_err(|e| format!("a bad mocap session event: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_read_back_as_written_and_bad_ones_are_named() {
        for e in [
            SessionEvent::Connected {
                names: Some(vec!["drone1".into(), "wand".into()]),
            },
            SessionEvent::Connected { names: None },
            SessionEvent::Names {
                names: vec!["a".into()],
            },
            SessionEvent::AwaitingNames,
        ] {
            let bytes = serde_json::to_vec(&e.to_json()).unwrap();
            assert_eq!(SessionEvent::from_json(&bytes).unwrap(), e);
        }
        assert_eq!(
            SessionEvent::AwaitingNames.to_json(),
            serde_json::json!({"event": "awaiting_names"})
        );
        let err = SessionEvent::from_json(br#"{"event":"exploded"}"#).unwrap_err();
        assert!(err.contains("exploded"), "{err}");
        assert!(SessionEvent::from_json(b"\xff").is_err());
    }
}
