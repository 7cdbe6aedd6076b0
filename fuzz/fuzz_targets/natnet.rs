#![no_main]
// The `natnet` target: fieldpilot::fuzzing::natnet.
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldpilot::fuzzing::natnet(data));
