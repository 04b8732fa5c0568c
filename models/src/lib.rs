//! a4a-models: the A4A policy families in candle, their checkpoint loaders and their
//! pre/post-processing.
//!
//! Synchronous and free of any networking: the server drives [`Policy`] from one model thread
//! per loaded model. See `docs/architecture.md` for how the pieces fit.

pub mod affordance;
pub mod batch_io;
pub mod checkpoint;
pub mod error;
pub mod flax;
pub mod geometry;
pub mod nn;
pub mod policies;
pub mod policy;
pub mod preprocess;
pub mod pt;
pub mod rtc;
pub mod sampling;

pub use error::{PolicyError, Result};
pub use policies::{LoadOptions, load, parse_dtype, peak_rss_bytes};
pub use policy::{
    ActionChunk, AffordanceSpec, BatchKey, CameraSpec, Event, EventSink, Family, Frame, Image, Instruction, NoEvents,
    Noise, Observation, Output, Pixels, PointQuery, PointTracks, Policy, PolicySpec, Prepared, PromptLimit, Request,
    Sampling, Stage, StopCondition, check_stop, stop_requested, with_stop,
};
pub use rtc::{ActionSpace, Guidance, PrefixSchedule};
