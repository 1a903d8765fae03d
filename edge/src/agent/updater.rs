//! The updater thread: a model update verified, loaded and canaried before the loop gets it.

use super::*;

/// Outcome of an update, as the updater reports it.
pub(super) struct Outcome {
    pub(super) outcome: UpdateOutcome,
    pub(super) counter: &'static str,
}

pub(super) enum Job {
    Model(Vec<u8>),
    RolledBack,
}

pub(super) struct Updater {
    pub(super) key: Option<VerifyingKey>,
    pub(super) contract: Contract,
    pub(super) checks: CheckConfig,
    pub(super) canary: CanaryConfig,
    pub(super) history: Arc<Mutex<History>>,
    pub(super) cmd: SyncSender<Command>,
    pub(super) out: mpsc::Sender<Outcome>,
    /// The running model's own instance for canary comparisons, and the one before it.
    pub(super) reference: Option<PhaseModel>,
    pub(super) previous: Option<PhaseModel>,
    /// [`AgentConfig::stream_embedding`] for the loop's instances.
    pub(super) stream_embedding: bool,
    pub(super) stop: Arc<AtomicBool>,
}

impl Updater {
    pub(super) fn run(mut self, jobs: Receiver<Job>) {
        while !self.stop.load(Ordering::Relaxed) {
            match jobs.recv_timeout(Duration::from_millis(100)) {
                Ok(Job::Model(bytes)) => {
                    let _span = tracing::info_span!("model_update", bytes = bytes.len()).entered();
                    let res = self.try_model(&bytes);
                    let out = match res {
                        Ok((version, rep)) => {
                            tracing::info!(
                                version,
                                windows = rep.windows,
                                disagreement_pct = rep.disagreement_pct,
                                "model update accepted; swapping"
                            );
                            Outcome {
                                outcome: UpdateOutcome {
                                    what: "model".into(),
                                    version,
                                    accepted: true,
                                    reason: format!(
                                        "ok: canary {} windows ({} failed the output checks), \
                                         {:.2} % RMS from the running model",
                                        rep.windows, rep.invalid, rep.disagreement_pct
                                    ),
                                },
                                counter: "update_model_accepted",
                            }
                        }
                        Err((version, e)) => {
                            tracing::warn!(version, error = %e, "model update rejected");
                            Outcome {
                                outcome: UpdateOutcome {
                                    what: "model".into(),
                                    version,
                                    accepted: false,
                                    reason: e.to_string().chars().take(1000).collect(),
                                },
                                counter: e.counter(),
                            }
                        }
                    };
                    let _ = self.out.send(out);
                }
                Ok(Job::RolledBack) => {
                    std::mem::swap(&mut self.reference, &mut self.previous);
                    self.previous = None;
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
    }

    fn try_model(
        &mut self,
        bytes: &[u8],
    ) -> Result<(u64, crate::update::CanaryReport), (u64, UpdateError)> {
        let running = self
            .reference
            .as_ref()
            .map(|m| m.manifest().version)
            .unwrap_or(0);
        let key = self.key.ok_or((0, UpdateError::no_key()))?;
        let u = verify_model_update(bytes, &key, &self.contract, running).map_err(|e| (0, e))?;
        let version = u.manifest.version;
        let fail = |e| (version, e);
        let mut cand = PhaseModel::load(&u.manifest, &u.onnx)
            .map_err(UpdateError::Load)
            .map_err(fail)?;
        // Wait (bounded) for enough clean buffered samples.
        let longest = self
            .reference
            .as_ref()
            .map_or(cand.window(), |r| r.window().max(cand.window()));
        let need = longest + self.canary.min_windows * self.canary.stride.max(1);
        let waited = Instant::now();
        let hist = loop {
            let h = self
                .history
                .lock()
                .map(|h| h.clone())
                .unwrap_or_else(|p| p.into_inner().clone());
            if h.len() >= need
                || waited.elapsed().as_secs_f64() > self.canary.wait_s
                || self.stop.load(Ordering::Relaxed)
            {
                break h;
            }
            std::thread::sleep(Duration::from_millis(200));
        };
        let rep = canary(
            &mut cand,
            self.reference.as_mut(),
            &hist,
            &self.canary,
            &self.checks,
            self.contract.rate_hz,
        )
        .map_err(fail)?;
        // The loop gets its own instance; this one becomes the canary reference.
        let mut for_loop = PhaseModel::load(&u.manifest, &u.onnx)
            .map_err(UpdateError::Load)
            .map_err(fail)?;
        // Streamed only if the canary found it equal to the full graph on every window.
        for_loop.set_streaming(self.stream_embedding && rep.stream_mismatch == 0);
        match self.cmd.try_send(Command::Model(Box::new(for_loop))) {
            Ok(()) => {}
            Err(_) => {
                return Err(fail(UpdateError::Canary(
                    "the loop's command queue is full".into(),
                )))
            }
        }
        self.previous = self.reference.replace(cand);
        Ok((version, rep))
    }
}
