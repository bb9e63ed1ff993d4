//! Fuzz target `grpc_command`: see `nursebot_server::fuzzing::grpc_command` for what the input means.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| nursebot_server::fuzzing::grpc_command(data));
