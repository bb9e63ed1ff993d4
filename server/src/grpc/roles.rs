//! Who may call what: the one table of gRPC methods and the roles allowed to call each, as the
//! proto's comments say. Every handler takes its method name from here, and every call is checked
//! against this table before it does anything.

use crate::auth::Role;
use Role::{Admin, Engineer, Nurse, Reviewer};

/// Motion commands, the lease and the heartbeat.
const OPERATORS: &[Role] = &[Nurse, Engineer, Admin];
/// Every authenticated user.
const EVERYONE: &[Role] = &Role::ALL;
/// Simulation controls.
const ENGINEERS: &[Role] = &[Engineer, Admin];
/// Storing patients.
const PATIENT_WRITERS: &[Role] = &[Nurse, Admin];
/// Reading records: everyone but engineers.
const RECORD_READERS: &[Role] = &[Nurse, Reviewer, Admin];
/// Comfort surveys.
const NURSES: &[Role] = &[Nurse];

macro_rules! methods {
    ($($name:ident = $service:literal / $method:literal : $roles:expr;)*) => {
        $(
            #[doc = concat!("`/nursebot.v1.", $service, "/", $method, "`.")]
            pub const $name: &str = concat!("/nursebot.v1.", $service, "/", $method);
        )*
        /// Every gRPC method with the roles that may call it.
        const MATRIX: &[(&str, &[Role])] = &[$(($name, $roles)),*];
    };
}

methods! {
    ACQUIRE_LEASE = "RobotControl" / "AcquireLease": OPERATORS;
    RELEASE_LEASE = "RobotControl" / "ReleaseLease": OPERATORS;
    HEARTBEAT = "RobotControl" / "Heartbeat": OPERATORS;
    START_TRANSFER = "RobotControl" / "StartTransfer": OPERATORS;
    CONFIRM_SLING = "RobotControl" / "ConfirmSling": OPERATORS;
    PAUSE = "RobotControl" / "Pause": OPERATORS;
    RESUME = "RobotControl" / "Resume": OPERATORS;
    ABORT = "RobotControl" / "Abort": OPERATORS;
    LOWER_ONTO = "RobotControl" / "LowerOnto": OPERATORS;
    RECOVER = "RobotControl" / "Recover": OPERATORS;
    EMERGENCY_STOP = "RobotControl" / "EmergencyStop": EVERYONE;
    RELEASE_EMERGENCY_STOP = "RobotControl" / "ReleaseEmergencyStop": OPERATORS;
    GET_STATE = "RobotControl" / "GetState": EVERYONE;
    STREAM_STATE = "RobotControl" / "StreamState": EVERYONE;
    STREAM_TELEMETRY = "Telemetry" / "StreamTelemetry": OPERATORS;
    SET_SPEED = "Simulation" / "SetSpeed": ENGINEERS;
    INJECT_FAULT = "Simulation" / "InjectFault": ENGINEERS;
    CLEAR_FAULTS = "Simulation" / "ClearFaults": ENGINEERS;
    POSE = "Kinematics" / "Pose": EVERYONE;
    FORWARD_KINEMATICS = "Kinematics" / "ForwardKinematics": EVERYONE;
    WORKSPACE = "Kinematics" / "Workspace": EVERYONE;
    PLAN_TRANSFER = "Kinematics" / "PlanTransfer": EVERYONE;
    CREATE_PATIENT = "Records" / "CreatePatient": PATIENT_WRITERS;
    LIST_PATIENTS = "Records" / "ListPatients": RECORD_READERS;
    LIST_TRANSFERS = "Records" / "ListTransfers": RECORD_READERS;
    GET_TRANSFER = "Records" / "GetTransfer": RECORD_READERS;
    SUBMIT_SURVEY = "Records" / "SubmitSurvey": NURSES;
    COMFORT_REPORT = "Records" / "ComfortReport": RECORD_READERS;
}

/// The roles that may call a method (full name, `/nursebot.v1.Service/Method`); `None` for a
/// method that is not in the API.
pub fn allowed_roles(method: &str) -> Option<&'static [Role]> {
    MATRIX
        .iter()
        .find(|(m, _)| *m == method)
        .map(|(_, roles)| *roles)
}

/// The whole table, in the proto's order: each method's full name and the roles that may call it
/// (for generating the role table in the docs, and for tests).
pub fn grpc_role_matrix() -> Vec<(&'static str, Vec<Role>)> {
    MATRIX.iter().map(|(m, r)| (*m, r.to_vec())).collect()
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
