#![no_main]
// The `qtm` target: fieldpilot::fuzzing::qtm.
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldpilot::fuzzing::qtm(data));
