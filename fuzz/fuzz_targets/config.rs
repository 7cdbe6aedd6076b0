#![no_main]
// The `config` target: fieldpilot::fuzzing::config.
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldpilot::fuzzing::config(data));
