#![no_main]
// The `mavlink_session` target: fieldpilot::fuzzing::mavlink_session.
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldpilot::fuzzing::mavlink_session(data));
