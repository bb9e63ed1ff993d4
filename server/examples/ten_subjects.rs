//! Scripts the paper's ten subjects (its Table 3) through whole transfers over gRPC on a running
//! `nursebot serve`, in accelerated simulated time, and prints each transfer's summary: the
//! example an engineer would start a test script from. It puts back the simulation speed it
//! found when it ends (or is interrupted with Ctrl-C), and a rerun reuses the subjects' patients
//! by ward code (`SUBJ-1` … `SUBJ-10`) instead of storing them again.
//!
//! ```sh
//! nursebot serve &                      # note the admin token it prints on first start
//! NURSEBOT_TOKEN=nbt_... cargo run -p nursebot-server --example ten_subjects -- http://127.0.0.1:50051
//! ```

use nursebot_server::grpc::{AuthedChannel, Bearer};
use nursebot_server::proto::records_client::RecordsClient;
use nursebot_server::proto::robot_control_client::RobotControlClient;
use nursebot_server::proto::simulation_client::SimulationClient;
use nursebot_server::proto::{
    AcquireLeaseRequest, CreatePatientRequest, GetStateRequest, GetTransferRequest, LeaseCommand,
    ListPatientsRequest, Patient, Phase, SetSpeedRequest, StartTransferRequest, Surface,
    SurfaceKind,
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

    // The speed it found (0 = as fast as possible), put back however the runs end: a server
    // left at "as fast as possible" burns a core with robot time racing ahead.
    let found = control
        .get_state(GetStateRequest {})
        .await?
        .into_inner()
        .speed_factor;
    sim.set_speed(SetSpeedRequest {
        factor: 0.0,
        as_fast_as_possible: true,
    })
    .await?;
    let result = tokio::select! {
        r = run(&mut control, &mut records) => r,
        _ = tokio::signal::ctrl_c() => Err(anyhow::anyhow!("interrupted")),
    };
    let restored = sim
        .set_speed(SetSpeedRequest {
            factor: found,
            as_fast_as_possible: found == 0.0,
        })
        .await;
    match &restored {
        Ok(_) if found == 0.0 => println!("speed restored: as fast as possible"),
        Ok(_) => println!("speed restored: {found}x real time"),
        Err(e) => eprintln!("could not restore the speed ({found}x): {e}"),
    }
    result?;
    restored?;
    Ok(())
}

type Control = RobotControlClient<AuthedChannel>;
type Records = RecordsClient<AuthedChannel>;

/// The stored patient of a subject: the one with its ward code if a previous run made it (a
/// rerun adds no duplicates), else a new one.
async fn subject_patient(
    records: &mut Records,
    ward_code: String,
    height_mm: f64,
    weight_kg: f64,
) -> anyhow::Result<Patient> {
    let found = records
        .list_patients(ListPatientsRequest {
            ward_code: ward_code.clone(),
        })
        .await?
        .into_inner()
        .patients
        .into_iter()
        .find(|p| p.ward_code == ward_code);
    if let Some(p) = found {
        return Ok(p);
    }
    Ok(records
        .create_patient(CreatePatientRequest {
            ward_code,
            height_mm,
            weight_kg,
        })
        .await?
        .into_inner())
}

/// The ten runs.
async fn run(control: &mut Control, records: &mut Records) -> anyhow::Result<()> {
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
        let patient =
            subject_patient(records, format!("SUBJ-{}", i + 1), height_mm, weight_kg).await?;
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
