//! Fuzz target `cli_jsonl`: see `nursebot_server::fuzzing::cli_jsonl` for what the input means.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| nursebot_server::fuzzing::cli_jsonl(data));
