//! nursebot-server: the `nursebot` binary's library: the on-board server (the application core
//! `robot`, REST and the web app, gRPC, the SQLite records, auth and metrics), the command-line
//! tools over the mechanism model and the transfer engine (`pose`, `fk`, `workspace`,
//! `simulate`), and the real-time clock the control loop runs against.

pub mod app;
pub mod audit;
pub mod auth;
pub mod cli;
pub mod connections;
pub mod db;
pub mod db_lock;
#[cfg(test)]
mod docs_tables;
pub mod fieldbus;
pub mod fleet;
#[doc(hidden)]
pub mod fuzzing;
pub mod grpc;
pub mod logsafe;
pub mod metrics;
pub mod plots;
pub mod proto;
pub mod proxy;
pub mod realtime;
pub mod records;
pub mod rest;
pub mod retention;
pub mod robot;
pub mod safety_log;
pub mod tls;
pub mod waiting;
pub mod web;
