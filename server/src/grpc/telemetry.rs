//! `nursebot.v1.Telemetry`: the loop's samples at a requested rate of robot time, and with
//! `include_pressure_maps` every new tactile frame too. Each stream reads the core's broadcast
//! through its own task and channel: a slow client skips samples, it never slows the loop.

use super::convert;
use super::{Ctx, deliver, stopped, stream_rate};
use crate::proto::telemetry_server::Telemetry;
use crate::proto::{StreamTelemetryRequest, TelemetrySample};
use robot_core::control::{PressureFrame, TelemetrySample as Sample};
use tokio::sync::broadcast::{self, error::RecvError};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

/// The stream's rate when none is asked for, Hz of robot time (proto).
const RATE_DEFAULT_HZ: f64 = 50.0;
/// Samples buffered for one client before the stream waits on it (ours).
const BUFFER: usize = 256;
/// Slack on robot time when thinning samples, s (ticks are exact multiples of the period).
const TIME_SLACK_S: f64 = 1e-9;

/// The next item of a broadcast that may not be subscribed (then never).
async fn next<T: Clone>(rx: &mut Option<broadcast::Receiver<T>>) -> Result<T, RecvError> {
    match rx {
        Some(rx) => rx.recv().await,
        None => std::future::pending().await,
    }
}

/// Resolves with the status a stream ends with before its client goes: its token was revoked, or
/// the server is stopping.
pub(super) async fn ended(
    revoked: std::pin::Pin<&mut impl Future<Output = ()>>,
    stop: &mut tokio::sync::watch::Receiver<bool>,
) -> Status {
    tokio::select! {
        () = revoked => super::revoked(),
        () = stopped(stop) => super::shutting_down(),
    }
}

#[tonic::async_trait]
impl Telemetry for Ctx {
    type StreamTelemetryStream = ReceiverStream<Result<TelemetrySample, Status>>;

    async fn stream_telemetry(
        &self,
        request: Request<StreamTelemetryRequest>,
    ) -> Result<Response<Self::StreamTelemetryStream>, Status> {
        let s = &self.state;
        let r = request.get_ref();
        let loop_hz = s.robot.params().control.rate_hz;
        let rate = stream_rate(r.rate_hz, RATE_DEFAULT_HZ.min(loop_hz), loop_hz, "rate_hz")?;
        let period_s = 1.0 / rate;
        let mut samples = Some(s.robot.subscribe_telemetry());
        let mut frames: Option<broadcast::Receiver<PressureFrame>> = r
            .include_pressure_maps
            .then(|| s.robot.subscribe_pressure());
        let (tx, rx) = mpsc::channel(BUFFER);
        let mut stop = self.stop.clone();
        let revoked = super::until_revoked(s, &request);
        tokio::spawn(async move {
            let mut next_s = f64::NEG_INFINITY;
            let mut latest: Option<Sample> = None;
            tokio::pin!(revoked);
            loop {
                let item = tokio::select! {
                    got = next(&mut samples) => match got {
                        Ok(sample) => {
                            latest = Some(sample);
                            if sample.t_s + TIME_SLACK_S < next_s {
                                continue;
                            }
                            next_s = sample.t_s + period_s;
                            convert::telemetry_sample(&sample)
                        }
                        Err(RecvError::Lagged(_)) => continue,
                        Err(RecvError::Closed) => return,
                    },
                    got = next(&mut frames) => match got {
                        Ok(frame) => convert::pressure_sample(&frame, latest.as_ref()),
                        Err(RecvError::Lagged(_)) => continue,
                        Err(RecvError::Closed) => {
                            frames = None;
                            continue;
                        }
                    },
                    () = tx.closed() => return,
                    status = ended(revoked.as_mut(), &mut stop) => {
                        let _ = tx.try_send(Err(status));
                        return;
                    }
                };
                if !deliver(&tx, item, &mut stop).await {
                    return;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}
