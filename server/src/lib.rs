//! a4a-server: serves robot policies over gRPC (`a4a.v1.PolicyService`) with dynamic
//! batching, streaming, health, reflection and Prometheus metrics.
//!
//! Layers, request side first: [`api`] turns protobuf into domain requests and checks what
//! the network can get wrong; [`service`] admits, preprocesses (off the model thread) and
//! queues; [`batcher`] decides which queued jobs share a forward pass; [`worker`] runs them on
//! one OS thread per model; [`server`] assembles the gRPC services and shuts down gracefully.

pub mod api;
pub mod batcher;
pub mod budget;
pub mod config;
pub mod embedded;
pub mod error;
pub mod exporter;
pub mod fit;
pub mod metrics;
pub mod openpi;
pub mod registry;
pub mod reload;
pub mod security;
pub mod server;
pub mod service;
pub mod session;
pub mod worker;

pub use batcher::BatchLimits;
pub use error::ServeError;
pub use registry::ModelSpec;
pub use server::{RunningServer, ServerOptions, start};
