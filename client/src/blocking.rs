//! A synchronous wrapper for callers without an async runtime (simulators, evaluation
//! scripts, C++/Python bindings). Each client owns a runtime with one background thread, which
//! keeps the connection serviced between calls (HTTP/2 pings, a server's GOAWAY on shutdown).

use std::sync::Arc;

use tokio::runtime::Runtime;

use crate::{
    ActionChunk, Affordance, AffordanceOptions, ClientError, ConnectOptions, ModelInfo, Observation, PointQuery,
    PredictOptions, Prediction, Result, StreamEvent,
};

/// A blocking client. Clones share the connection and the runtime.
#[derive(Debug, Clone)]
pub struct Client {
    inner: crate::Client,
    runtime: Arc<Runtime>,
}

impl Client {
    /// Connects to `endpoint` (see [`crate::Client::connect`]).
    pub fn connect(endpoint: impl Into<String>) -> Result<Self> {
        Self::connect_with(endpoint, &ConnectOptions::default())
    }

    /// Connects with TLS and/or a bearer token (see [`crate::Client::connect_with`]).
    pub fn connect_with(endpoint: impl Into<String>, options: &ConnectOptions) -> Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("a4a-client")
            .enable_all()
            .build()
            .map_err(ClientError::Runtime)?;
        let inner = runtime.block_on(crate::Client::connect_with(endpoint, options))?;
        Ok(Client { inner, runtime: Arc::new(runtime) })
    }

    /// The async client underneath.
    pub fn as_async(&self) -> &crate::Client {
        &self.inner
    }

    /// The served models.
    pub fn list_models(&self) -> Result<Vec<ModelInfo>> {
        self.runtime.block_on(self.inner.list_models())
    }

    /// One model's description.
    pub fn model_info(&self, name: &str) -> Result<ModelInfo> {
        self.runtime.block_on(self.inner.model_info(name))
    }

    /// One action chunk for `observation`.
    pub fn predict(&self, model: &str, observation: Observation) -> Result<ActionChunk> {
        self.runtime.block_on(self.inner.predict(model, observation))
    }

    /// One action chunk with its timing, with per-request options.
    pub fn predict_with(&self, model: &str, observation: Observation, options: &PredictOptions) -> Result<Prediction> {
        self.runtime.block_on(self.inner.predict_with(model, observation, options))
    }

    /// Point tracks (and fitted motions) from a stage-one model.
    pub fn predict_affordance(
        &self,
        model: &str,
        observation: Observation,
        query: PointQuery,
        options: &AffordanceOptions,
    ) -> Result<Affordance> {
        self.runtime.block_on(self.inner.predict_affordance(model, observation, query, options))
    }

    /// Opens a control session; its ticks never block (see [`crate::Session`]).
    pub fn open_session(&self, options: crate::SessionOptions) -> Result<Session> {
        let inner = self.runtime.block_on(crate::Session::open(&self.inner, options))?;
        Ok(Session { inner, _runtime: Arc::clone(&self.runtime) })
    }

    /// The chunk step by step, as an iterator of events ending with [`StreamEvent::Done`].
    pub fn predict_stream(&self, model: &str, observation: Observation, options: &PredictOptions) -> Result<Stream> {
        let inner = self.runtime.block_on(self.inner.predict_stream(model, observation, options))?;
        Ok(Stream { inner, runtime: Arc::clone(&self.runtime) })
    }
}

/// The events of a blocking `predict_stream`.
pub struct Stream {
    inner: crate::PredictStream,
    runtime: Arc<Runtime>,
}

impl Iterator for Stream {
    type Item = Result<StreamEvent>;

    fn next(&mut self) -> Option<Self::Item> {
        self.runtime.block_on(self.inner.next()).transpose()
    }
}

/// A blocking control session: [`crate::Session`] kept serviced by the client's runtime.
pub struct Session {
    inner: crate::Session,
    _runtime: Arc<Runtime>,
}

impl std::ops::Deref for Session {
    type Target = crate::Session;

    fn deref(&self) -> &crate::Session {
        &self.inner
    }
}
