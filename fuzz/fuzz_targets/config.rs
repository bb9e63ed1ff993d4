//! Fuzz target `config`: see `nursebot_server::fuzzing::config` for what the input means.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| nursebot_server::fuzzing::config(data));
