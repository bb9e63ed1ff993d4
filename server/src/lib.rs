//! nursebot-server: the `nursebot` binary's library. Today it holds the command-line tools over
//! the mechanism model (`pose`, `fk`, `workspace`); the on-board server grows here.

pub mod cli;
