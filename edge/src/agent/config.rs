//! The agent's configuration file (`exo-edge run --config F`, JSON5).

use super::*;

/// The agent's configuration (`exo-edge run --config F`, JSON5).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id (default: `s` + the start time in Unix milliseconds).
    pub session: Option<String>,
    /// Sample source.
    pub source: SourceConfig,
    /// Startup model folder (`manifest.json` + `model.onnx`); none: time-based estimation
    /// until a model update arrives.
    pub model: Option<PathBuf>,
    /// Refuse a startup model whose manifest does not verify with the fleet key.
    pub require_signed_model: bool,
    /// The fleet's ed25519 public key (hex or base64), pinned.
    pub fleet_public_key: Option<String>,
    /// ... or a file holding it.
    pub fleet_public_key_file: Option<PathBuf>,
    /// Signed template files (JSON) installed at start.
    pub templates: Vec<PathBuf>,
    /// Without template files: templates and fallback calibration from the simulated fleet
    /// population (built at start, a few seconds).
    pub fleet_prior: bool,
    /// Clock: 1 = real time, N = N× faster (tests, demos), 0 = as fast as possible.
    pub speed: f64,
    /// Stop after this many seconds of samples (default: run until the source ends or a stop).
    pub duration_s: Option<f64>,
    /// Samples per `ImuBatch`.
    pub batch_samples: usize,
    /// Seconds between `DeviceStatus` heartbeats.
    pub status_period_s: f64,
    /// Publish every `PhaseEstimate` (else only in the status).
    pub publish_phase: bool,
    /// Tick deadline, ms (default: the sample period).
    pub deadline_ms: Option<f64>,
    /// Ticks the loop → I/O queue holds (a full queue is counted, never waited on).
    pub queue_ticks: usize,
    /// Run the loop thread under SCHED_FIFO at this priority (1–99; Linux, needs
    /// CAP_SYS_NICE). Without it the loop runs at normal priority. A failure is logged and the
    /// loop runs at normal priority.
    pub rt_priority: Option<i32>,
    /// Lock the process's memory when the loop starts (`mlockall`, current and future pages;
    /// Linux, needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK), so that no tick waits for
    /// a page the kernel has swapped out, and pre-fault the loop thread's stack. A failure is
    /// logged and the loop runs unlocked (`RtSummary::memory_locked` says which).
    pub lock_memory: bool,
    /// Compute the TCTST embedding's convolutions one new column per sample (the model's
    /// graph after them in tract) when the model allows it and matches its full graph at load;
    /// `false` runs the whole graph every tick (for comparison).
    pub stream_embedding: bool,
    /// Zenoh.
    pub zenoh: exo_net::ZenohConfig,
    /// Outbox.
    pub spool: SpoolConfig,
    /// Loop core.
    pub core: CoreConfig,
    /// Canary and rollback of model updates.
    pub canary: CanaryConfig,
    /// Safety limits applied to templates.
    pub template_limits: TemplateLimits,
    /// Which planner makes the joint targets.
    pub planner: PlannerConfig,
}

/// The trajectory planner's strategy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Strategy {
    /// Terrain templates θ(φ) (the paper's strategy 1; the per-wearer refit replaces them).
    #[default]
    Templates,
    /// The step-wise predictor's next-stride curve at each heel strike of either leg (the
    /// paper's strategy 2), the templates until it has a stride history.
    Stepwise,
}

/// The planner section of the agent's config.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// `templates` (default) or `stepwise`.
    pub strategy: Strategy,
    /// With `stepwise`: the folder `exo-train stride` exported (`stride.json` +
    /// `stride.onnx`), for the source's layout.
    pub stride_predictor: Option<PathBuf>,
}

impl Default for AgentConfig {
    fn default() -> Self {
        AgentConfig {
            fleet: "lab".into(),
            device: "exo-001".into(),
            session: None,
            source: SourceConfig::default(),
            model: None,
            require_signed_model: true,
            fleet_public_key: None,
            fleet_public_key_file: None,
            templates: vec![],
            fleet_prior: true,
            speed: 1.0,
            duration_s: None,
            batch_samples: 10,
            status_period_s: 1.0,
            publish_phase: true,
            deadline_ms: None,
            queue_ticks: 4096,
            rt_priority: None,
            lock_memory: false,
            stream_embedding: true,
            zenoh: exo_net::ZenohConfig::default(),
            spool: SpoolConfig::default(),
            core: CoreConfig::default(),
            canary: CanaryConfig::default(),
            template_limits: TemplateLimits::default(),
            planner: PlannerConfig::default(),
        }
    }
}

impl AgentConfig {
    /// Reads a JSON5 config file.
    pub fn read(path: &std::path::Path) -> Result<AgentConfig, AgentError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| AgentError::Config(format!("{}: {e}", path.display())))?;
        json5::from_str(&text).map_err(|e| AgentError::Config(format!("{}: {e}", path.display())))
    }

    /// The pinned fleet key, if configured.
    pub fn public_key(&self) -> Result<Option<VerifyingKey>, AgentError> {
        let text = match (&self.fleet_public_key, &self.fleet_public_key_file) {
            (Some(k), _) => k.clone(),
            (None, Some(p)) => std::fs::read_to_string(p).map_err(|e| {
                AgentError::Config(format!("fleet_public_key_file {}: {e}", p.display()))
            })?,
            (None, None) => return Ok(None),
        };
        signing::parse_public_key(&text)
            .map(Some)
            .map_err(|e| AgentError::Config(format!("fleet public key: {e}")))
    }
}
