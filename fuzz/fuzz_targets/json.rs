#![no_main]
// The `json` target: fieldpilot::fuzzing::json.
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldpilot::fuzzing::json(data));
