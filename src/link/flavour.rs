//! PX4 versus ArduPilot: how each autopilot encodes its flight modes (PROTOCOLS.md D6). **Pure.**
//!
//! - PX4's HEARTBEAT `custom_mode` packs `main << 16 | sub << 24` (OFFBOARD = 0x0006_0000,
//!   AUTO.TAKEOFF = 0x0204_0000, AUTO.LOITER = 0x0304_0000, AUTO.LAND = 0x0604_0000), but in
//!   MAV_CMD_DO_SET_MODE it takes the *small* numbers: p2 = main, p3 = sub (a packed word there
//!   truncates to 0 and is silently ignored).
//! - ArduCopter's `custom_mode` is a plain number in both: GUIDED 4, LOITER 5, LAND 9, BRAKE 17.

use serde::{Deserialize, Serialize};
use std::borrow::Cow;

/// The autopilot family, from the HEARTBEAT's `autopilot` field (PX4 12, ArduPilot 3) or the
/// config.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Flavour {
    Px4,
    Ardupilot,
}

impl Flavour {
    /// MAV_AUTOPILOT values.
    pub const PX4_AUTOPILOT: u8 = 12;
    pub const ARDUPILOT_AUTOPILOT: u8 = 3;

    pub fn from_autopilot(autopilot: u8) -> Option<Flavour> {
        match autopilot {
            Self::PX4_AUTOPILOT => Some(Flavour::Px4),
            Self::ARDUPILOT_AUTOPILOT => Some(Flavour::Ardupilot),
            _ => None,
        }
    }

    pub fn autopilot(self) -> u8 {
        match self {
            Flavour::Px4 => Self::PX4_AUTOPILOT,
            Flavour::Ardupilot => Self::ARDUPILOT_AUTOPILOT,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Flavour::Px4 => "px4",
            Flavour::Ardupilot => "ardupilot",
        }
    }
}

impl std::str::FromStr for Flavour {
    type Err = String;
    fn from_str(s: &str) -> Result<Flavour, String> {
        match s {
            "px4" => Ok(Flavour::Px4),
            "ardupilot" => Ok(Flavour::Ardupilot),
            _ => Err(format!("unknown flavour {s:?} (px4 or ardupilot)")),
        }
    }
}

/// The modes fieldpilot uses, independent of the autopilot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlightMode {
    /// External velocity setpoints: PX4 OFFBOARD, ArduCopter GUIDED.
    Offboard,
    /// Hold position: PX4 AUTO.LOITER, ArduCopter BRAKE (or LOITER).
    Hold,
    /// PX4 AUTO.TAKEOFF (ArduCopter takes off in GUIDED with NAV_TAKEOFF).
    Takeoff,
    /// Autopilot landing: PX4 AUTO.LAND, ArduCopter LAND.
    Land,
    /// Anything else (manual, stabilised, mission, RTL, …).
    Other,
}

/// PX4 main modes and AUTO sub-modes.
pub mod px4 {
    pub const MAIN_MANUAL: u8 = 1;
    pub const MAIN_POSCTL: u8 = 3;
    pub const MAIN_AUTO: u8 = 4;
    pub const MAIN_OFFBOARD: u8 = 6;
    pub const SUB_READY: u8 = 1;
    pub const SUB_TAKEOFF: u8 = 2;
    pub const SUB_LOITER: u8 = 3;
    pub const SUB_MISSION: u8 = 4;
    pub const SUB_RTL: u8 = 5;
    pub const SUB_LAND: u8 = 6;

    /// The HEARTBEAT packing.
    pub fn pack(main: u8, sub: u8) -> u32 {
        (u32::from(main) << 16) | (u32::from(sub) << 24)
    }

    pub fn unpack(custom_mode: u32) -> (u8, u8) {
        (
            ((custom_mode >> 16) & 0xff) as u8,
            ((custom_mode >> 24) & 0xff) as u8,
        )
    }
}

/// ArduCopter mode numbers.
pub mod copter {
    pub const STABILIZE: u32 = 0;
    pub const ALT_HOLD: u32 = 2;
    pub const AUTO: u32 = 3;
    pub const GUIDED: u32 = 4;
    pub const LOITER: u32 = 5;
    pub const RTL: u32 = 6;
    pub const LAND: u32 = 9;
    pub const POSHOLD: u32 = 16;
    pub const BRAKE: u32 = 17;
}

/// The HEARTBEAT `custom_mode` of `mode` (`Other` → the flavour's manual mode).
pub fn custom_mode(flavour: Flavour, mode: FlightMode) -> u32 {
    match flavour {
        Flavour::Px4 => match mode {
            FlightMode::Offboard => px4::pack(px4::MAIN_OFFBOARD, 0),
            FlightMode::Hold => px4::pack(px4::MAIN_AUTO, px4::SUB_LOITER),
            FlightMode::Takeoff => px4::pack(px4::MAIN_AUTO, px4::SUB_TAKEOFF),
            FlightMode::Land => px4::pack(px4::MAIN_AUTO, px4::SUB_LAND),
            FlightMode::Other => px4::pack(px4::MAIN_POSCTL, 0),
        },
        Flavour::Ardupilot => match mode {
            FlightMode::Offboard | FlightMode::Takeoff => copter::GUIDED,
            FlightMode::Hold => copter::BRAKE,
            FlightMode::Land => copter::LAND,
            FlightMode::Other => copter::STABILIZE,
        },
    }
}

/// The vehicle's own name for its mode, as its ground stations show it (`OFFBOARD`,
/// `AUTO.LOITER`, `GUIDED`, `LAND`, …; unknown numbers as `MAIN 9` / `MODE 27`). A known mode's
/// name is a static string: the loop names every vehicle's mode every step.
pub fn mode_name(flavour: Flavour, custom_mode: u32) -> Cow<'static, str> {
    let name = match flavour {
        Flavour::Px4 => {
            let (main, sub) = px4::unpack(custom_mode);
            match (main, sub) {
                (1, _) => "MANUAL",
                (2, _) => "ALTCTL",
                (3, _) => "POSCTL",
                (px4::MAIN_AUTO, 1) => "AUTO.READY",
                (px4::MAIN_AUTO, 2) => "AUTO.TAKEOFF",
                (px4::MAIN_AUTO, 3) => "AUTO.LOITER",
                (px4::MAIN_AUTO, 4) => "AUTO.MISSION",
                (px4::MAIN_AUTO, 5) => "AUTO.RTL",
                (px4::MAIN_AUTO, 6) => "AUTO.LAND",
                (px4::MAIN_AUTO, 7) => "AUTO.RTGS",
                (px4::MAIN_AUTO, 8) => "AUTO.FOLLOW_TARGET",
                (px4::MAIN_AUTO, 9) => "AUTO.PRECLAND",
                (px4::MAIN_AUTO, sub) => return Cow::Owned(format!("AUTO.{sub}")),
                (5, _) => "ACRO",
                (6, _) => "OFFBOARD",
                (7, _) => "STABILIZED",
                (8, _) => "RATTITUDE",
                (main, _) => return Cow::Owned(format!("MAIN {main}")),
            }
        }
        Flavour::Ardupilot => match custom_mode {
            0 => "STABILIZE",
            1 => "ACRO",
            2 => "ALT_HOLD",
            3 => "AUTO",
            4 => "GUIDED",
            5 => "LOITER",
            6 => "RTL",
            7 => "CIRCLE",
            9 => "LAND",
            11 => "DRIFT",
            13 => "SPORT",
            16 => "POSHOLD",
            17 => "BRAKE",
            18 => "THROW",
            20 => "GUIDED_NOGPS",
            21 => "SMART_RTL",
            n => return Cow::Owned(format!("MODE {n}")),
        },
    };
    Cow::Borrowed(name)
}

/// What a HEARTBEAT's `custom_mode` means.
pub fn decode_mode(flavour: Flavour, custom_mode: u32) -> FlightMode {
    match flavour {
        Flavour::Px4 => match px4::unpack(custom_mode) {
            (px4::MAIN_OFFBOARD, _) => FlightMode::Offboard,
            (px4::MAIN_AUTO, px4::SUB_LOITER) => FlightMode::Hold,
            (px4::MAIN_AUTO, px4::SUB_TAKEOFF) => FlightMode::Takeoff,
            (px4::MAIN_AUTO, px4::SUB_LAND) => FlightMode::Land,
            _ => FlightMode::Other,
        },
        Flavour::Ardupilot => match custom_mode {
            copter::GUIDED => FlightMode::Offboard,
            copter::BRAKE | copter::LOITER | copter::POSHOLD => FlightMode::Hold,
            copter::LAND => FlightMode::Land,
            _ => FlightMode::Other,
        },
    }
}

/// MAV_CMD_DO_SET_MODE parameters (p1 base mode, p2 custom main mode, p3 sub-mode).
pub fn set_mode_params(flavour: Flavour, mode: FlightMode) -> [f32; 3] {
    const CUSTOM_MODE_ENABLED: f32 = 1.0;
    match flavour {
        Flavour::Px4 => {
            let (main, sub) = px4::unpack(custom_mode(Flavour::Px4, mode));
            [CUSTOM_MODE_ENABLED, f32::from(main), f32::from(sub)]
        }
        Flavour::Ardupilot => [CUSTOM_MODE_ENABLED, custom_mode(flavour, mode) as f32, 0.0],
    }
}

/// The mode a DO_SET_MODE asks for (what the mock vehicle does with one).
pub fn mode_from_set_mode(flavour: Flavour, p2: f32, p3: f32) -> Option<u32> {
    if !(p2.is_finite() && p3.is_finite()) || p2 < 0.0 || p3 < 0.0 {
        return None;
    }
    match flavour {
        // PX4 casts to uint8_t: a packed word keeps only its low byte (0 for 0x60000).
        Flavour::Px4 => Some(px4::pack((p2 as u32) as u8, (p3 as u32) as u8)),
        Flavour::Ardupilot => Some(p2 as u32),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_packing_matches_protocols_md() {
        assert_eq!(custom_mode(Flavour::Px4, FlightMode::Offboard), 0x0006_0000);
        assert_eq!(custom_mode(Flavour::Px4, FlightMode::Takeoff), 0x0204_0000);
        assert_eq!(custom_mode(Flavour::Px4, FlightMode::Hold), 0x0304_0000);
        assert_eq!(custom_mode(Flavour::Px4, FlightMode::Land), 0x0604_0000);
        // DO_SET_MODE takes the small numbers.
        assert_eq!(
            set_mode_params(Flavour::Px4, FlightMode::Offboard),
            [1.0, 6.0, 0.0]
        );
        assert_eq!(
            set_mode_params(Flavour::Px4, FlightMode::Land),
            [1.0, 4.0, 6.0]
        );
        // A packed word in p2 would truncate (PX4 casts to u8): the vehicle side sees mode 0.
        assert_eq!(
            mode_from_set_mode(Flavour::Px4, 0x60000 as f32, 0.0),
            Some(0)
        );
    }

    #[test]
    fn ardupilot_numbers_and_round_trips() {
        assert_eq!(custom_mode(Flavour::Ardupilot, FlightMode::Offboard), 4);
        assert_eq!(custom_mode(Flavour::Ardupilot, FlightMode::Hold), 17);
        assert_eq!(
            set_mode_params(Flavour::Ardupilot, FlightMode::Land),
            [1.0, 9.0, 0.0]
        );
        assert_eq!(
            decode_mode(Flavour::Ardupilot, copter::LOITER),
            FlightMode::Hold
        );
        for f in [Flavour::Px4, Flavour::Ardupilot] {
            for m in [FlightMode::Offboard, FlightMode::Hold, FlightMode::Land] {
                assert_eq!(decode_mode(f, custom_mode(f, m)), m, "{f:?} {m:?}");
                let [_, p2, p3] = set_mode_params(f, m);
                assert_eq!(mode_from_set_mode(f, p2, p3), Some(custom_mode(f, m)));
            }
        }
        assert_eq!(Flavour::from_autopilot(12), Some(Flavour::Px4));
        assert_eq!(Flavour::from_autopilot(3), Some(Flavour::Ardupilot));
        assert_eq!(Flavour::from_autopilot(8), None);
        assert_eq!(mode_from_set_mode(Flavour::Ardupilot, f32::NAN, 0.0), None);
    }

    #[test]
    fn modes_are_named_as_the_ground_stations_name_them() {
        let px4 = |main: u32, sub: u32| mode_name(Flavour::Px4, (main << 16) | (sub << 24));
        assert_eq!(px4(6, 0), "OFFBOARD");
        assert_eq!(px4(3, 0), "POSCTL");
        assert_eq!(px4(4, 3), "AUTO.LOITER");
        assert_eq!(px4(4, 6), "AUTO.LAND");
        assert_eq!(px4(4, 42), "AUTO.42");
        assert_eq!(px4(9, 0), "MAIN 9");
        for m in [
            FlightMode::Offboard,
            FlightMode::Takeoff,
            FlightMode::Hold,
            FlightMode::Land,
        ] {
            // What the loop names every step is a static string, not an allocation.
            assert!(
                matches!(
                    mode_name(Flavour::Px4, custom_mode(Flavour::Px4, m)),
                    Cow::Borrowed(_)
                ),
                "{m:?}"
            );
            assert!(
                matches!(
                    mode_name(Flavour::Ardupilot, custom_mode(Flavour::Ardupilot, m)),
                    Cow::Borrowed(_)
                ),
                "{m:?}"
            );
        }
        assert_eq!(mode_name(Flavour::Ardupilot, 4), "GUIDED");
        assert_eq!(mode_name(Flavour::Ardupilot, 21), "SMART_RTL");
        assert_eq!(mode_name(Flavour::Ardupilot, 27), "MODE 27");
    }
}
