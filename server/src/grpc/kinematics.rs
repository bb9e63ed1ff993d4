//! `nursebot.v1.Kinematics`: the mechanism model and the planner without moving anything: a pose's
//! inverse kinematics, forward kinematics, the workspace report and a transfer's plan.

use super::Ctx;
use super::convert::{self, mechanism_status, robot_status};
use super::gate::caller;
use crate::proto::kinematics_server::Kinematics;
use crate::proto::{
    ForwardKinematicsReply, ForwardKinematicsRequest, PlanTransferReply, PlanTransferRequest,
    PoseReply, PoseRequest, WorkspaceReply, WorkspaceRequest,
};
use crate::robot::RobotError;
use robot_core::mechanism::{LEGS, Payload};
use robot_core::{Mechanism, Pose};
use tonic::{Request, Response, Status};

/// Threads one workspace analysis uses (ours: the control loop keeps the rest of the cores).
const WORKSPACE_THREADS: usize = 2;

impl Ctx {
    fn mechanism(&self) -> &Mechanism {
        self.state.robot.planner().mechanism()
    }
}

/// A pose from the API; `prefix` qualifies field names in errors (`guess.`).
fn pose(r: &PoseRequest, prefix: &str) -> Result<Pose, Status> {
    Pose::from_degrees(r.x_m, r.z_m, r.pitch_deg, r.yaw_deg)
        .map_err(|e| mechanism_status(e, prefix))
}

/// The answer to a `Pose` request: the pose's inverse kinematics, condition, quasi-static rod
/// forces and every limit it breaks.
pub(super) fn pose_reply(m: &Mechanism, r: &PoseRequest) -> Result<PoseReply, Status> {
    let pose = pose(r, "")?;
    // Quasi-static forces do not depend on the payload's inertia, so no length is needed.
    let payload = Payload::new(r.payload_kg, 0.0).map_err(|e| mechanism_status(e, ""))?;
    let analysis = m.analyse(&pose);
    let mut violations = analysis.violations.clone();
    let forces = match m.static_forces(&pose, &payload) {
        Ok(f) => {
            violations.extend(m.force_violations(&f));
            f.to_vec()
        }
        Err(_) => Vec::new(),
    };
    let (condition_number, singular) = convert::condition(analysis.condition_number);
    let legs = &analysis.legs;
    Ok(PoseReply {
        rod_lengths_m: legs.rod_lengths_m.to_vec(),
        u_joint_deg: legs.u_joint_rad.iter().map(|a| a.to_degrees()).collect(),
        s_joint_deg: legs.s_joint_rad.iter().map(|a| a.to_degrees()).collect(),
        condition_number,
        singular,
        within_limits: violations.is_empty(),
        violations: violations.iter().map(convert::violation).collect(),
        rod_forces_n: forces,
    })
}

/// The answer to a `ForwardKinematics` request: the pose four rod lengths put the platform in.
pub(super) fn forward_kinematics_reply(
    m: &Mechanism,
    r: &ForwardKinematicsRequest,
) -> Result<ForwardKinematicsReply, Status> {
    let rods: [f64; LEGS] = r.rod_lengths_m.as_slice().try_into().map_err(|_| {
        convert::invalid(
            "rod_lengths_m",
            format!(
                "{LEGS} rod lengths are needed (legs 1–{LEGS}, m), got {}",
                r.rod_lengths_m.len()
            ),
        )
    })?;
    let guess = match &r.guess {
        Some(g) => pose(g, "guess.")?,
        None => m.home(),
    };
    let fk = m
        .forward_kinematics(&rods, &guess)
        .map_err(|e| mechanism_status(e, ""))?;
    Ok(ForwardKinematicsReply {
        x_m: fk.pose.x_m(),
        y_m: fk.y_m,
        z_m: fk.pose.z_m(),
        pitch_deg: fk.pose.pitch_rad().to_degrees(),
        yaw_deg: fk.pose.yaw_rad().to_degrees(),
        iterations: u32::try_from(fk.iterations).unwrap_or(u32::MAX),
    })
}

#[tonic::async_trait]
impl Kinematics for Ctx {
    async fn pose(&self, request: Request<PoseRequest>) -> Result<Response<PoseReply>, Status> {
        pose_reply(self.mechanism(), request.get_ref()).map(Response::new)
    }

    async fn forward_kinematics(
        &self,
        request: Request<ForwardKinematicsRequest>,
    ) -> Result<Response<ForwardKinematicsReply>, Status> {
        forward_kinematics_reply(self.mechanism(), request.get_ref()).map(Response::new)
    }

    async fn workspace(
        &self,
        request: Request<WorkspaceRequest>,
    ) -> Result<Response<WorkspaceReply>, Status> {
        let s = &self.state;
        let robot = s.robot.params().clone();
        let raw = request.get_ref().step_mm;
        let default_step_mm = robot_core::units::file_mm(robot.workspace.default_step_m);
        let step_mm = if raw == 0.0 { default_step_mm } else { raw };
        let (min_mm, max_mm) = robot_core::RobotParams::grid_step_range_mm();
        if !(step_mm >= min_mm && step_mm <= max_mm) {
            return Err(convert::invalid(
                "step_mm",
                format!(
                    "{step_mm} is out of range: must be from {min_mm} to {max_mm} mm (0 for the default {default_step_mm} mm)"
                ),
            ));
        }
        let permit = self.workspace.clone().try_acquire_owned().map_err(|_| {
            Status::unavailable(
                "a workspace analysis is already running; try again when it has finished",
            )
        })?;
        let mechanism = self.mechanism().clone();
        let report = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let report = robot_core::workspace::analyse_workspace(
                &mechanism,
                &robot,
                step_mm / 1000.0,
                WORKSPACE_THREADS,
                &|_, _| {},
            )?;
            let json = crate::cli::workspace::report_json(&report, &robot);
            Ok::<_, robot_core::workspace::WorkspaceError>((report, json))
        })
        .await
        .map_err(|e| convert::internal("workspace analysis task", e))?;
        let (report, json) = report.map_err(|e| Status::invalid_argument(e.to_string()))?;
        let p = &report.position;
        Ok(Response::new(WorkspaceReply {
            volume_m3: p.volume_m3,
            cylinder_diameter_mm: p.cylinder.map_or(0.0, |c| c.diameter_m * 1000.0),
            cylinder_height_mm: p.cylinder.map_or(0.0, |c| c.height_m() * 1000.0),
            system_covers_all: report.system.covers_all(),
            spreader_alone_covers_all: report.system.spreader_alone_covers_all(),
            report_json: serde_json::to_string(&json)
                .map_err(|e| convert::internal("encoding the workspace report", e))?,
        }))
    }

    async fn plan_transfer(
        &self,
        request: Request<PlanTransferRequest>,
    ) -> Result<Response<PlanTransferReply>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        let r = request.get_ref();
        let robot = &s.robot;
        let patient = if r.patient_id != 0 {
            robot.patient(r.patient_id).await.map_err(robot_status)?
        } else {
            robot_core::plan::Patient::new(r.height_mm, r.weight_kg, robot.params())
                .map_err(|e| robot_status(e.into()))?
        };
        let from = convert::surface(r.from.as_ref(), "from", robot.params())?;
        let to = convert::surface(r.to.as_ref(), "to", robot.params())?;
        let reply = match robot.plan(&user, patient, from, to, r.distance_m).await {
            Ok(plan) => PlanTransferReply {
                feasible: true,
                reason: String::new(),
                duration_s: plan.duration_s(),
                stages: convert::planned_stages(&plan),
                seat_advice: None,
            },
            Err(RobotError::Infeasible(reason)) => {
                let advice = robot
                    .seat_advice(patient, from, to, r.distance_m)
                    .await
                    .map_err(robot_status)?;
                PlanTransferReply {
                    feasible: false,
                    reason,
                    duration_s: 0.0,
                    stages: Vec::new(),
                    seat_advice: advice.map(|a| crate::proto::SeatAdvice {
                        surface: a.side.field().to_string(),
                        kind: convert::surface_kind_code(a.kind),
                        refused_mm: a.refused_mm,
                        seat_mm: a.seat_mm,
                        highest: a.bound == robot_core::plan::Bound::Highest,
                        message: a.to_string(),
                    }),
                }
            }
            Err(e) => return Err(robot_status(e)),
        };
        Ok(Response::new(reply))
    }
}
