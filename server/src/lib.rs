//! nursebot-server: the `nursebot` binary's library: the command-line tools over the mechanism
//! model and the transfer engine (`pose`, `fk`, `workspace`, `simulate`) and the real-time clock the
//! control loop runs against. The on-board server grows here.

pub mod app;
pub mod auth;
pub mod cli;
pub mod db;
#[doc(hidden)]
pub mod fuzzing;
pub mod grpc;
pub mod metrics;
pub mod plots;
pub mod proto;
pub mod realtime;
pub mod records;
pub mod rest;
pub mod robot;
pub mod web;
