//! `nursebot.v1.RobotControl`: the lease, the heartbeat, the transfer commands, the emergency stop
//! and the robot's state, once or as a stream.

use super::convert::{self, command_reply, robot_status};
use super::gate::caller;
use super::telemetry::ended;
use super::{Ctx, deliver, stream_rate};
use crate::proto::robot_control_server::RobotControl;
use crate::proto::{
    AcquireLeaseRequest, CommandReply, EmergencyStopRequest, GetStateRequest, HeartbeatReply,
    Lease, LeaseCommand, RobotState, StartTransferReply, StartTransferRequest, StreamStateRequest,
    SurfaceCommand,
};
use crate::robot::Door;
use robot_core::control::Command;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio::time::MissedTickBehavior;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

/// StreamState's rate when none is asked for, Hz (proto).
const STATE_RATE_DEFAULT_HZ: f64 = 10.0;
/// StreamState's highest rate, Hz (proto).
const STATE_RATE_MAX_HZ: f64 = 100.0;

/// The RobotControl service's own steps.
impl Ctx {
    /// A motion command that needs the lease.
    async fn leased(
        &self,
        request: Request<LeaseCommand>,
        command: Command,
    ) -> Result<Response<CommandReply>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        let phase = s
            .robot
            .leased(&user, &request.get_ref().lease_id, command)
            .await
            .map_err(robot_status)?;
        Ok(Response::new(command_reply(phase)))
    }

    /// A lowering onto a surface: after an abort in transport, or as a recovery.
    async fn lower(
        &self,
        request: Request<SurfaceCommand>,
        recovery: bool,
    ) -> Result<Response<CommandReply>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        let r = request.get_ref();
        let surface = convert::surface(r.surface.as_ref(), "surface", s.robot.params())?;
        let phase = s
            .robot
            .lower_onto(&user, &r.lease_id, surface, recovery)
            .await
            .map_err(robot_status)?;
        Ok(Response::new(command_reply(phase)))
    }
}

#[tonic::async_trait]
impl RobotControl for Ctx {
    async fn acquire_lease(
        &self,
        request: Request<AcquireLeaseRequest>,
    ) -> Result<Response<Lease>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        let r = request.get_ref();
        let lease = s
            .robot
            .acquire_lease(&user, &r.holder, r.take_over, &r.reason)
            .await
            .map_err(robot_status)?;
        Ok(Response::new(convert::lease(Some(lease), None)))
    }

    async fn release_lease(
        &self,
        request: Request<LeaseCommand>,
    ) -> Result<Response<Lease>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        s.robot
            .release_lease(&user, &request.get_ref().lease_id)
            .await
            .map_err(robot_status)?;
        Ok(Response::new(convert::lease(s.robot.lease(), Some(&user))))
    }

    async fn heartbeat(
        &self,
        request: Request<LeaseCommand>,
    ) -> Result<Response<HeartbeatReply>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        s.robot
            .heartbeat(&user, &request.get_ref().lease_id)
            .await
            .map_err(robot_status)?;
        Ok(Response::new(HeartbeatReply {
            heartbeat_timeout_ms: robot_core::units::file_ms(
                s.robot.params().control.heartbeat_timeout_s,
            ),
        }))
    }

    async fn start_transfer(
        &self,
        request: Request<StartTransferRequest>,
    ) -> Result<Response<StartTransferReply>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        let r = request.get_ref();
        if r.patient_id <= 0 {
            return Err(convert::invalid(
                "patient_id",
                "a stored patient's id is required (see Records.CreatePatient)",
            ));
        }
        let from = convert::surface(r.from.as_ref(), "from", s.robot.params())?;
        let to = convert::surface(r.to.as_ref(), "to", s.robot.params())?;
        // The start moves the robot only while this call waits (`presence` is dropped with
        // it when the client goes or tonic ends it at its deadline), and never past the
        // caller's `grpc-timeout` (or the default without one).
        let now = std::time::Instant::now();
        let deadline = crate::waiting::grpc_deadline(
            request
                .metadata()
                .get("grpc-timeout")
                .and_then(|v| v.to_str().ok()),
            now,
        )
        .unwrap_or(now + crate::waiting::START_DEADLINE);
        let (presence, waiting) = crate::waiting::waiting(deadline);
        let (transfer_id, phase, planned_duration_s) = s
            .robot
            .start_transfer(
                &user,
                &r.lease_id,
                r.patient_id,
                from,
                to,
                r.distance_m,
                waiting,
            )
            .await
            .map_err(robot_status)?;
        drop(presence);
        Ok(Response::new(StartTransferReply {
            transfer_id,
            phase: convert::phase(phase).into(),
            phase_name: phase.name().to_string(),
            planned_duration_s,
        }))
    }

    async fn confirm_sling(
        &self,
        request: Request<LeaseCommand>,
    ) -> Result<Response<CommandReply>, Status> {
        self.leased(request, Command::ConfirmSling).await
    }

    async fn pause(
        &self,
        request: Request<LeaseCommand>,
    ) -> Result<Response<CommandReply>, Status> {
        self.leased(request, Command::Pause).await
    }

    async fn resume(
        &self,
        request: Request<LeaseCommand>,
    ) -> Result<Response<CommandReply>, Status> {
        self.leased(request, Command::Resume).await
    }

    async fn abort(
        &self,
        request: Request<LeaseCommand>,
    ) -> Result<Response<CommandReply>, Status> {
        self.leased(request, Command::Abort).await
    }

    async fn lower_onto(
        &self,
        request: Request<SurfaceCommand>,
    ) -> Result<Response<CommandReply>, Status> {
        self.lower(request, false).await
    }

    async fn recover(
        &self,
        request: Request<SurfaceCommand>,
    ) -> Result<Response<CommandReply>, Status> {
        self.lower(request, true).await
    }

    async fn emergency_stop(
        &self,
        request: Request<EmergencyStopRequest>,
    ) -> Result<Response<CommandReply>, Status> {
        let user = caller(&request)?;
        // The core stops first and then audits the reason.
        let phase = self
            .state
            .robot
            .emergency_stop(&user, &request.get_ref().reason, Door::Grpc)
            .await
            .map_err(robot_status)?;
        Ok(Response::new(command_reply(phase)))
    }

    async fn release_emergency_stop(
        &self,
        request: Request<LeaseCommand>,
    ) -> Result<Response<CommandReply>, Status> {
        // The robot stays held.
        self.leased(request, Command::ReleaseEmergencyStop).await
    }

    async fn get_state(
        &self,
        request: Request<GetStateRequest>,
    ) -> Result<Response<RobotState>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        Ok(Response::new(convert::robot_state(
            &s.robot,
            &user,
            &s.fleet_sync,
        )))
    }

    type StreamStateStream = ReceiverStream<Result<RobotState, Status>>;

    async fn stream_state(
        &self,
        request: Request<StreamStateRequest>,
    ) -> Result<Response<Self::StreamStateStream>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        let rate = stream_rate(
            request.get_ref().rate_hz,
            STATE_RATE_DEFAULT_HZ,
            STATE_RATE_MAX_HZ,
            "rate_hz",
        )?;
        let (tx, rx) = mpsc::channel(4);
        let robot = s.robot.clone();
        let sync = s.fleet_sync.clone();
        let mut stop = self.stop.clone();
        let revoked = super::until_revoked(s, &request);
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
            tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
            tokio::pin!(revoked);
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    () = tx.closed() => return,
                    status = ended(revoked.as_mut(), &mut stop) => {
                        let _ = tx.try_send(Err(status));
                        return;
                    }
                }
                if !deliver(&tx, convert::robot_state(&robot, &user, &sync), &mut stop).await {
                    return;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}
