//! Scripts the paper's ten subjects (its Table 3) through whole transfers over gRPC on a running
//! `nursebot serve`, in accelerated simulated time, and prints each transfer's summary: the
//! example an engineer would start a test script from.
//!
//! ```sh
//! nursebot serve &                      # note the admin token it prints on first start
//! NURSEBOT_TOKEN=nbt_... cargo run -p nursebot-server --example ten_subjects -- http://127.0.0.1:50051
//! ```

use nursebot_server::grpc::Bearer;
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_server::proto::{
    AcquireLeaseRequest, CreatePatientRequest, GetStateRequest, GetTransferRequest, LeaseCommand,
    Phase, SetSpeedRequest, StartTransferRequest, Surface, SurfaceKind,
};
use std::time::{Duration, Instant};
use tonic::transport::Channel;

/// The paper's Table 3: height, mm, and weight, kg.
const SUBJECTS: [(f64, f64); 10] = robot_core::plan::PAPER_SUBJECTS;
/// Surface pairs the runs cycle through.
const PAIRS: [(SurfaceKind, SurfaceKind); 5] = [
    (SurfaceKind::Chair, SurfaceKind::Bed),
    (SurfaceKind::Wheelchair, SurfaceKind::Sofa),
    (SurfaceKind::Bed, SurfaceKind::Commode),
    (SurfaceKind::Sofa, SurfaceKind::Wheelchair),
    (SurfaceKind::Commode, SurfaceKind::Chair),
];
/// Longest a run may take in wall time.
const RUN_TIMEOUT: Duration = Duration::from_secs(120);

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let addr = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "http://127.0.0.1:50051".to_string());
    let token = std::env::var("NURSEBOT_TOKEN")
        .map_err(|_| anyhow::anyhow!("set NURSEBOT_TOKEN to an admin token"))?;
    let bearer = Bearer::new(&token)?;
    let channel = Channel::from_shared(addr.clone())?.connect().await?;
    let mut control = RobotControlClient::with_interceptor(channel.clone(), bearer.clone());
    let mut records = RecordsClient::with_interceptor(channel.clone(), bearer.clone());
    let mut sim = SimulationClient::with_interceptor(channel, bearer);

    sim.set_speed(SetSpeedRequest {
        factor: 0.0,
        as_fast_as_possible: true,
    })
    .await?;
    let lease = control
        .acquire_lease(AcquireLeaseRequest {
            holder: "ten_subjects example".into(),
            take_over: false,
            reason: String::new(),
        })
        .await?
        .into_inner();
    println!(
        "subject  height  weight  from -> to               transfer  outcome     wall s  max rod force N"
    );
    for (i, (height_mm, weight_kg)) in SUBJECTS.into_iter().enumerate() {
        let patient = records
            .create_patient(CreatePatientRequest {
                ward_code: format!("SUBJ-{}", i + 1),
                height_mm,
                weight_kg,
            })
            .await?
            .into_inner();
        let (from, to) = PAIRS[i % PAIRS.len()];
        let started = Instant::now();
        let reply = control
            .start_transfer(StartTransferRequest {
                lease_id: lease.lease_id.clone(),
                patient_id: patient.id,
                from: Some(Surface {
                    kind: from as i32,
                    seat_height_mm: None,
                }),
                to: Some(Surface {
                    kind: to as i32,
                    seat_height_mm: None,
                }),
                distance_m: None,
            })
            .await?
            .into_inner();
        let mut confirmed = false;
        let outcome = loop {
            control
                .heartbeat(LeaseCommand {
                    lease_id: lease.lease_id.clone(),
                })
                .await?;
            let state = control.get_state(GetStateRequest {}).await?.into_inner();
            let phase = Phase::try_from(state.phase).unwrap_or(Phase::Unspecified);
            match phase {
                Phase::AwaitingSling if !confirmed => {
                    control
                        .confirm_sling(LeaseCommand {
                            lease_id: lease.lease_id.clone(),
                        })
                        .await?;
                    confirmed = true;
                }
                Phase::Completed
                | Phase::Aborted
                | Phase::Held
                | Phase::EmergencyStopped
                | Phase::Recovered => break state.phase_name,
                _ => {}
            }
            if started.elapsed() > RUN_TIMEOUT {
                break "timed out".to_string();
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        };
        let detail = records
            .get_transfer(GetTransferRequest {
                transfer_id: reply.transfer_id,
            })
            .await?
            .into_inner();
        let max_force = detail
            .stages
            .iter()
            .flat_map(|s| s.max_force_n.iter().copied())
            .fold(0.0f64, f64::max);
        println!(
            "{:>7}  {:>6.0}  {:>6.0}  {:<24} {:>8}  {:<10} {:>7.2}  {:>8.0}",
            i + 1,
            height_mm,
            weight_kg,
            format!("{} -> {}", from.as_str_name(), to.as_str_name())
                .to_lowercase()
                .replace("surface_kind_", ""),
            reply.transfer_id,
            outcome,
            started.elapsed().as_secs_f64(),
            max_force
        );
    }
    control
        .release_lease(LeaseCommand {
            lease_id: lease.lease_id,
        })
        .await?;
    Ok(())
}
