//! `nursebot-crash`: kills a `nursebot serve` with SIGKILL at random moments of transfers, many
//! times over one database, restarting it each time, and checks after every kill that nothing
//! acknowledged was lost and that the restarted robot recovers (see `nursebot_tests::crash`).
//! Prints one line per trial and a summary; exits 1 on the first trial that fails a check.
//! `scripts/crash-trials.sh` builds the server and runs it.

use anyhow::Context;
use clap::Parser;
use nursebot_tests::crash::{CrashRun, TrialPlan, loss_bound_s};
use robot_core::rng::Rng;
use std::process::ExitCode;

/// Kill the server at random moments of transfers and check what survives.
#[derive(Parser)]
struct Args {
    /// Number of trials.
    #[arg(long, default_value_t = 20)]
    trials: u32,
    /// Seed of the kill moments and faults: the same seed gives the same plans.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Simulated time runs this many times real time during a trial (0.5 to 50).
    #[arg(long, default_value_t = 10.0)]
    speed_factor: f64,
}

/// Speed factors the trials accept: slower takes too long, faster leaves the client's 20 ms
/// poll too coarse to see the phases.
const SPEED_RANGE: (f64, f64) = (0.5, 50.0);

#[tokio::main]
async fn main() -> anyhow::Result<ExitCode> {
    let args = Args::parse();
    anyhow::ensure!(
        (1..=10_000).contains(&args.trials),
        "--trials must be 1 to 10000"
    );
    anyhow::ensure!(
        args.speed_factor >= SPEED_RANGE.0 && args.speed_factor <= SPEED_RANGE.1,
        "--speed-factor must be {} to {}",
        SPEED_RANGE.0,
        SPEED_RANGE.1
    );
    let mut rng = Rng::new(args.seed);
    let mut run = CrashRun::start()
        .await
        .map_err(anyhow::Error::msg)
        .context("starting the first server")?;
    println!(
        "{} trials, seed {}, speed factor {}, telemetry loss bound {:.3} s",
        args.trials,
        args.seed,
        args.speed_factor,
        loss_bound_s(args.speed_factor)
    );
    println!(
        "trial  kill at  fault              phase at kill      lost (s)  recovery  intact (transfers/surveys/commands)"
    );
    let mut worst_lost_s: f64 = 0.0;
    let mut recoveries = 0;
    for n in 1..=args.trials {
        let plan = TrialPlan::random(&mut rng, args.speed_factor);
        match run.trial(&plan).await {
            Ok(r) => {
                worst_lost_s = worst_lost_s.max(r.telemetry_lost_s.unwrap_or(0.0));
                recoveries += usize::from(r.recovery_required);
                println!(
                    "{n:>5}  {:>6.0}%  {:<17}  {:<17}  {:>8}  {:<8}  {}/{}/{}",
                    plan.kill_at_fraction * 100.0,
                    r.fault_seen.as_deref().unwrap_or("-"),
                    r.phase_at_kill,
                    r.telemetry_lost_s
                        .map_or("-".to_string(), |l| format!("{l:.3}")),
                    if r.recovery_required { "done" } else { "-" },
                    r.transfers_intact,
                    r.surveys_intact,
                    r.commands_intact,
                );
            }
            Err(e) => {
                eprintln!("trial {n} ({plan:?}) failed: {e}");
                return Ok(ExitCode::FAILURE);
            }
        }
    }
    println!(
        "all {} trials passed: integrity ok, nothing acknowledged lost, {recoveries} recoveries, \
         worst telemetry loss {worst_lost_s:.3} s",
        args.trials
    );
    Ok(ExitCode::SUCCESS)
}
