//! `nursebot.v1.Records`: patients, transfers, surveys and the comfort report, through the records
//! logic the REST API shares (`crate::records`). The gate (`grpc/gate.rs`) has let the caller in.

use super::Ctx;
use super::convert::{self, robot_status};
use super::gate::caller;
use crate::proto::records_server::Records;
use crate::proto::{
    ComfortReportReply, ComfortReportRequest, CreatePatientRequest, GetTransferRequest,
    ListPatientsReply, ListPatientsRequest, ListTransfersReply, ListTransfersRequest, Patient,
    SubmitSurveyRequest, Survey, TransferDetail,
};
use crate::records::{self, ComfortLevel, TransferFilter};
use tonic::{Request, Response, Status};

/// A filter's time bounds and patient, checked.
fn filter(
    patient_id: i64,
    since: &str,
    until: &str,
    outcome: Option<records::Outcome>,
) -> Result<TransferFilter, Status> {
    if patient_id < 0 {
        return Err(convert::invalid(
            "patient_id",
            "must be a patient's id, or 0 for every patient",
        ));
    }
    let patient_id = (patient_id != 0).then_some(patient_id);
    TransferFilter::new(patient_id, Some(since), Some(until), outcome).map_err(robot_status)
}

fn db_status(e: crate::db::DbError) -> Status {
    robot_status(e.into())
}

#[tonic::async_trait]
impl Records for Ctx {
    async fn create_patient(
        &self,
        request: Request<CreatePatientRequest>,
    ) -> Result<Response<Patient>, Status> {
        let s = &self.state;
        let r = request.get_ref();
        let ward = records::ward_code(&r.ward_code).map_err(robot_status)?;
        let p = records::new_patient(s.robot.params(), ward, r.height_mm, r.weight_kg)
            .map_err(robot_status)?;
        let row = s.records.create_patient(&p).await.map_err(db_status)?;
        Ok(Response::new(convert::patient(row)))
    }

    async fn list_patients(
        &self,
        request: Request<ListPatientsRequest>,
    ) -> Result<Response<ListPatientsReply>, Status> {
        let s = &self.state;
        let raw = request.get_ref().ward_code.trim();
        let ward = (!raw.is_empty()).then(|| records::ward_code(raw));
        let ward = ward.transpose().map_err(robot_status)?;
        let rows = s.records.patients(ward.as_ref()).await.map_err(db_status)?;
        Ok(Response::new(ListPatientsReply {
            patients: rows.into_iter().map(convert::patient).collect(),
        }))
    }

    async fn list_transfers(
        &self,
        request: Request<ListTransfersRequest>,
    ) -> Result<Response<ListTransfersReply>, Status> {
        let s = &self.state;
        let r = request.get_ref();
        let outcome = records::outcome(Some(&r.outcome)).map_err(robot_status)?;
        let f = filter(r.patient_id, &r.since, &r.until, outcome)?;
        let limit = (r.limit != 0).then_some(i64::from(r.limit));
        let page = records::page(limit, Some(i64::from(r.offset))).map_err(robot_status)?;
        let (rows, total) = s.records.transfers(&f, page).await.map_err(db_status)?;
        Ok(Response::new(ListTransfersReply {
            transfers: rows.into_iter().map(convert::transfer).collect(),
            total: u64::try_from(total).unwrap_or(0),
        }))
    }

    async fn get_transfer(
        &self,
        request: Request<GetTransferRequest>,
    ) -> Result<Response<TransferDetail>, Status> {
        let s = &self.state;
        let id = request.get_ref().transfer_id;
        let store = &s.records;
        let transfer = store.transfer(id).await.map_err(db_status)?;
        let stages = store.stage_summaries(id).await.map_err(db_status)?;
        let faults = store.faults(id).await.map_err(db_status)?;
        let survey = store.survey(id).await.map_err(db_status)?;
        Ok(Response::new(TransferDetail {
            transfer: Some(convert::transfer(transfer)),
            stages: stages.iter().map(convert::stage_summary).collect(),
            faults: faults.iter().map(convert::fault_record).collect(),
            survey: survey.map(convert::survey),
        }))
    }

    async fn submit_survey(
        &self,
        request: Request<SubmitSurveyRequest>,
    ) -> Result<Response<Survey>, Status> {
        let s = &self.state;
        let user = caller(&request)?;
        let r = request.into_inner();
        let level = |field: &str, given: &str| {
            ComfortLevel::parse(given.trim()).map_err(|e| convert::invalid(field, e))
        };
        let answers = [
            level("starting", &r.starting)?,
            level("lifting", &r.lifting)?,
            level("steady", &r.steady)?,
            level("lowering", &r.lowering)?,
            level("overall", &r.overall)?,
        ];
        let input = records::SurveyInput {
            answers,
            comment: r.comment,
        };
        let row = records::submit_survey(&s.robot, user.id, r.transfer_id, &input)
            .await
            .map_err(robot_status)?;
        Ok(Response::new(convert::survey(row)))
    }

    async fn comfort_report(
        &self,
        request: Request<ComfortReportRequest>,
    ) -> Result<Response<ComfortReportReply>, Status> {
        let s = &self.state;
        let r = request.get_ref();
        let f = filter(r.patient_id, &r.since, &r.until, None)?;
        let report = s.records.comfort_report(&f).await.map_err(db_status)?;
        Ok(Response::new(convert::comfort_report(&report)))
    }
}
