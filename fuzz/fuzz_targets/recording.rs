#![no_main]
// The `recording` target: fieldpilot::fuzzing::recording.
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldpilot::fuzzing::recording(data));
