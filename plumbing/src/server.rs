//! Serving a tonic router until the stop signal, the same way in the learner and the scheduler.
//!
//! The caller's `stopping` future resolves when the process is asked to stop and, on its way,
//! sets the `stop` watch that every task and stream selects on. Graceful shutdown then waits for
//! clients to close their connections; actors that keep retrying would hold it open forever, so
//! [`SHUTDOWN_GRACE`] after the stop the remaining connections are dropped.

use std::future::Future;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::watch;
use tonic::transport::server::{Router, TcpIncoming};

/// How long open connections may take to close after the stop signal.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(2);

/// Serves `router` on `listener` until `stopping` has resolved and the connections closed (or
/// [`SHUTDOWN_GRACE`] passed after `stop` was set).
pub async fn serve_until_stopped(
    router: Router,
    listener: TcpListener,
    stopping: impl Future<Output = ()> + Send,
    mut stop: watch::Receiver<bool>,
) -> Result<(), tonic::transport::Error> {
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    let server = router.serve_with_incoming_shutdown(incoming, stopping);
    tokio::select! {
        served = server => served,
        _ = async {
            let _ = stop.wait_for(|s| *s).await;
            tokio::time::sleep(SHUTDOWN_GRACE).await;
        } => {
            tracing::warn!("connections still open {SHUTDOWN_GRACE:?} after the stop; dropping them");
            Ok(())
        }
    }
}

/// gRPC reflection of `traffic.v1` and of the health service, in both versions of the
/// reflection protocol: `grpc.reflection.v1` and `grpc.reflection.v1alpha`, which older clients
/// still ask (Python's grpcio-reflection 1.86, grpcurl before 1.9). Serve both.
#[allow(clippy::type_complexity, reason = "the two servers' types are tonic-reflection's own")]
pub fn reflection() -> Result<
    (
        tonic_reflection::server::v1::ServerReflectionServer<impl tonic_reflection::server::v1::ServerReflection>,
        tonic_reflection::server::v1alpha::ServerReflectionServer<
            impl tonic_reflection::server::v1alpha::ServerReflection,
        >,
    ),
    tonic_reflection::server::Error,
> {
    let builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    Ok((builder().build_v1()?, builder().build_v1alpha()?))
}
