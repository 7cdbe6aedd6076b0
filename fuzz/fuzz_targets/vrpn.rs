#![no_main]
// The `vrpn` target: fieldpilot::fuzzing::vrpn.
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldpilot::fuzzing::vrpn(data));
