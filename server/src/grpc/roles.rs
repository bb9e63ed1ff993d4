//! The table of gRPC methods, each with the operation it is (the roles that may do each
//! operation are the one permission table, [`Operation::roles`], shared with REST), as the
//! proto's comments say. Every call is checked against it before it does anything.

use crate::auth::{Operation, Role};
use Operation::{
    Control, EmergencyStop, Kinematics, LiveTelemetry, Observe, ReadRecords, Simulate,
    SubmitSurvey, WritePatients,
};

macro_rules! methods {
    ($($name:ident = $service:literal / $method:literal : $op:expr;)*) => {
        $(
            #[doc = concat!("`/nursebot.v1.", $service, "/", $method, "`.")]
            pub const $name: &str = concat!("/nursebot.v1.", $service, "/", $method);
        )*
        /// Every gRPC method with the operation it is (who may: [`Operation::roles`]).
        const MATRIX: &[(&str, Operation)] = &[$(($name, $op)),*];
    };
}

methods! {
    ACQUIRE_LEASE = "RobotControl" / "AcquireLease": Control;
    RELEASE_LEASE = "RobotControl" / "ReleaseLease": Control;
    HEARTBEAT = "RobotControl" / "Heartbeat": Control;
    START_TRANSFER = "RobotControl" / "StartTransfer": Control;
    CONFIRM_SLING = "RobotControl" / "ConfirmSling": Control;
    PAUSE = "RobotControl" / "Pause": Control;
    RESUME = "RobotControl" / "Resume": Control;
    ABORT = "RobotControl" / "Abort": Control;
    LOWER_ONTO = "RobotControl" / "LowerOnto": Control;
    RECOVER = "RobotControl" / "Recover": Control;
    EMERGENCY_STOP = "RobotControl" / "EmergencyStop": EmergencyStop;
    RELEASE_EMERGENCY_STOP = "RobotControl" / "ReleaseEmergencyStop": Control;
    GET_STATE = "RobotControl" / "GetState": Observe;
    STREAM_STATE = "RobotControl" / "StreamState": Observe;
    STREAM_TELEMETRY = "Telemetry" / "StreamTelemetry": LiveTelemetry;
    SET_SPEED = "Simulation" / "SetSpeed": Simulate;
    INJECT_FAULT = "Simulation" / "InjectFault": Simulate;
    CLEAR_FAULTS = "Simulation" / "ClearFaults": Simulate;
    POSE = "Kinematics" / "Pose": Kinematics;
    FORWARD_KINEMATICS = "Kinematics" / "ForwardKinematics": Kinematics;
    WORKSPACE = "Kinematics" / "Workspace": Kinematics;
    PLAN_TRANSFER = "Kinematics" / "PlanTransfer": Kinematics;
    CREATE_PATIENT = "Records" / "CreatePatient": WritePatients;
    LIST_PATIENTS = "Records" / "ListPatients": ReadRecords;
    LIST_TRANSFERS = "Records" / "ListTransfers": ReadRecords;
    GET_TRANSFER = "Records" / "GetTransfer": ReadRecords;
    SUBMIT_SURVEY = "Records" / "SubmitSurvey": SubmitSurvey;
    COMFORT_REPORT = "Records" / "ComfortReport": ReadRecords;
}

/// The roles that may call a method (full name, `/nursebot.v1.Service/Method`); `None` for a
/// method that is not in the API.
pub fn allowed_roles(method: &str) -> Option<&'static [Role]> {
    operation(method).map(|(_, op)| op.roles())
}

/// The operation a method (full name) is, with the table's own copy of the name; `None` for a
/// method that is not in the API (health, reflection).
pub(super) fn operation(method: &str) -> Option<(&'static str, Operation)> {
    MATRIX.iter().find(|(m, _)| *m == method).copied()
}

/// The whole table, in the proto's order: each method's full name and the roles that may call it
/// (for generating the role table in the docs, and for tests).
pub fn grpc_role_matrix() -> Vec<(&'static str, Vec<Role>)> {
    MATRIX
        .iter()
        .map(|(m, op)| (*m, op.roles().to_vec()))
        .collect()
}

/// The method's short name (`AcquireLease`), for messages.
pub(super) fn short_name(method: &str) -> &str {
    method.rsplit('/').next().unwrap_or(method)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `/nursebot.v1.Service/Method` for every `rpc` of the proto, in order.
    fn proto_methods() -> Vec<String> {
        let text = include_str!("../../../proto/nursebot/v1/nursebot.proto");
        let mut service = None;
        let mut out = Vec::new();
        for line in text.lines().map(str::trim) {
            if line.starts_with("//") {
                continue;
            }
            if let Some(rest) = line.strip_prefix("service ") {
                service = rest.split_whitespace().next().map(str::to_string);
            }
            if let (Some(rest), Some(s)) = (line.strip_prefix("rpc "), &service) {
                let name: String = rest.chars().take_while(|c| c.is_alphanumeric()).collect();
                out.push(format!("/nursebot.v1.{s}/{name}"));
            }
        }
        out
    }

    #[test]
    fn the_table_lists_exactly_the_proto_methods() {
        let table: Vec<String> = grpc_role_matrix()
            .into_iter()
            .map(|(m, _)| m.to_string())
            .collect();
        assert_eq!(table, proto_methods());
        assert!(grpc_role_matrix().iter().all(|(_, r)| !r.is_empty()));
    }

    #[test]
    fn the_table_says_what_the_proto_says() {
        assert_eq!(allowed_roles(EMERGENCY_STOP), Some(&Role::ALL[..]));
        assert_eq!(allowed_roles(SUBMIT_SURVEY), Some(&[Role::Nurse][..]));
        assert!(
            !allowed_roles(LIST_PATIENTS)
                .unwrap()
                .contains(&Role::Engineer)
        );
        assert!(
            !allowed_roles(ACQUIRE_LEASE)
                .unwrap()
                .contains(&Role::Reviewer)
        );
        assert!(!allowed_roles(SET_SPEED).unwrap().contains(&Role::Nurse));
        assert_eq!(allowed_roles("/nursebot.v1.RobotControl/Nothing"), None);
        assert_eq!(short_name(START_TRANSFER), "StartTransfer");
    }
}
