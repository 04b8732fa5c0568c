//! `a4a.v1.AdminService`: operator calls. The auth layer gives every path outside the policy
//! service, health and reflection the `admin` scope, so no robot token reaches these.

use std::sync::Arc;

use a4a_proto::v1 as pb;
use a4a_proto::v1::admin_service_server::AdminService;
use tonic::Status;

use super::Reloader;
use crate::error::ServeError;

/// The admin service over a [`Reloader`].
#[derive(Clone)]
pub struct AdminApi {
    reloader: Arc<Reloader>,
}

impl AdminApi {
    /// The service.
    pub fn new(reloader: Arc<Reloader>) -> Self {
        AdminApi { reloader }
    }
}

#[tonic::async_trait]
impl AdminService for AdminApi {
    async fn reload_models(
        &self,
        request: tonic::Request<pb::ReloadModelsRequest>,
    ) -> Result<tonic::Response<pb::ReloadModelsResponse>, Status> {
        if !self.reloader.can_reload() {
            return Err(ServeError::Unsupported(
                "this server has no checkpoint directories to reload from (its models were given in-process)".into(),
            )
            .into());
        }
        if self.reloader.draining.is_cancelled() {
            return Err(ServeError::Unavailable("the server is shutting down".into()).into());
        }
        let names = request.into_inner().models;
        let reports = self.reloader.reload(&names).await?;
        Ok(tonic::Response::new(pb::ReloadModelsResponse { reloads: reports.iter().map(|r| r.to_pb()).collect() }))
    }

    async fn reload_status(
        &self,
        _request: tonic::Request<pb::ReloadStatusRequest>,
    ) -> Result<tonic::Response<pb::ReloadModelsResponse>, Status> {
        let reloads = self.reloader.status().iter().map(|r| r.to_pb()).collect();
        Ok(tonic::Response::new(pb::ReloadModelsResponse { reloads }))
    }
}
