#![no_main]
// The `http_body` target: fieldpilot::fuzzing::http_body.
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldpilot::fuzzing::http_body(data));
