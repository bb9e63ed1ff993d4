//! `nursebot.v1.Simulation`: simulated time's speed, fault injection and clearing. Refused
//! (FAILED_PRECONDITION) on real hardware.

use super::Ctx;
use super::convert::{self, robot_status};
use super::gate::caller;
use crate::proto::simulation_server::Simulation;
use crate::proto::{
    ClearFaultsReply, ClearFaultsRequest, InjectFaultReply, InjectFaultRequest, SetSpeedReply,
    SetSpeedRequest,
};
use tonic::{Request, Response, Status};

/// Longest fault spec read, characters (ours: the longest real one, such as
/// `encoder-dropout:4@86400.125`, is under 40).
const SPEC_MAX_CHARS: usize = 100;

#[tonic::async_trait]
impl Simulation for Ctx {
    async fn set_speed(
        &self,
        request: Request<SetSpeedRequest>,
    ) -> Result<Response<SetSpeedReply>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        let r = request.get_ref();
        // The core takes 0 for "as fast as possible"; the API says so with its own flag.
        if !r.as_fast_as_possible && r.factor == 0.0 {
            return Err(convert::invalid(
                "factor",
                "0 is out of range: 0.1–1000 times real time; set as_fast_as_possible to run as fast as the loop goes",
            ));
        }
        let asked = if r.as_fast_as_possible { 0.0 } else { r.factor };
        let factor = s
            .robot
            .set_speed(&user, asked)
            .await
            .map_err(robot_status)?;
        Ok(Response::new(SetSpeedReply {
            factor,
            as_fast_as_possible: factor == 0.0,
        }))
    }

    async fn inject_fault(
        &self,
        request: Request<InjectFaultRequest>,
    ) -> Result<Response<InjectFaultReply>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        let spec = request.get_ref().spec.trim();
        // Refused before it is parsed, so no error echoes a huge spec back.
        let chars = spec.chars().count();
        if chars > SPEC_MAX_CHARS {
            return Err(convert::invalid(
                "spec",
                format!(
                    "is {chars} characters; a fault spec is at most {SPEC_MAX_CHARS} \
                     (KIND[:ROD]@SECONDS, e.g. rod-stall:2@12.5)"
                ),
            ));
        }
        let at_robot_time_s = s
            .robot
            .inject_fault(&user, spec)
            .await
            .map_err(robot_status)?;
        Ok(Response::new(InjectFaultReply { at_robot_time_s }))
    }

    async fn clear_faults(
        &self,
        request: Request<ClearFaultsRequest>,
    ) -> Result<Response<ClearFaultsReply>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        s.robot.clear_faults(&user).await.map_err(robot_status)?;
        Ok(Response::new(ClearFaultsReply {}))
    }
}
