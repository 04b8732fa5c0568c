//! The server's own [`ModelLoader`]: each model of the start-up plan, loaded again from the same
//! directory with the same settings.

use super::ModelLoader;
use crate::config::{self, PlannedModel, Resolved};
use crate::embedded::Materialized;
use crate::registry::{ModelSpec, checkpoint_version};

/// Reloads the models of a plan from their directories.
pub struct PlanLoader {
    models: Vec<(PlannedModel, Resolved)>,
}

impl PlanLoader {
    /// The loader of `plan`; embedded models are read from `embedded`'s directory, which must
    /// outlive the server.
    pub fn new(plan: &[PlannedModel], embedded: Option<&Materialized>) -> Result<Self, config::ConfigError> {
        let models =
            plan.iter().map(|m| config::resolve(m, embedded).map(|at| (m.clone(), at))).collect::<Result<_, _>>()?;
        Ok(PlanLoader { models })
    }
}

impl PlanLoader {
    fn planned(&self, name: &str) -> Result<&(PlannedModel, Resolved), String> {
        self.models
            .iter()
            .find(|(m, _)| m.name == name)
            .ok_or_else(|| format!("model {name:?} is not in the start-up configuration"))
    }
}

impl ModelLoader for PlanLoader {
    fn version(&self, name: &str) -> Result<String, String> {
        let (_, at) = self.planned(name)?;
        checkpoint_version(&at.dir).map_err(|e| format!("{}: {e}", at.source))
    }

    fn load(&self, name: &str) -> Result<ModelSpec, String> {
        let (m, at) = self.planned(name)?;
        config::load_from(m, at).map_err(|e| e.to_string())
    }
}
