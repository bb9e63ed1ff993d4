//! Fuzz target `rest_input`: see `nursebot_server::fuzzing::rest_input` for what the input means.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| nursebot_server::fuzzing::rest_input(data));
