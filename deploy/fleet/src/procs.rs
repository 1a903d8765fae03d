//! Child processes of the fleet tools: spawned with their output in a log file, interrupted
//! (SIGINT, the clean stop of every exo program) and killed if they are still running when
//! their handle is dropped.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// Starts `exo-router serve --listen tcp/127.0.0.1:PORT` (`bin`: the `exo-router` binary) with
/// its output in `log`, and waits until it listens.
pub fn spawn_router(bin: &Path, port: u16, log: &Path, env: &[(&str, String)]) -> Result<Proc> {
    let p = Proc::spawn(
        "router",
        bin,
        &[
            "serve".into(),
            "--listen".into(),
            format!("tcp/127.0.0.1:{port}"),
        ],
        log,
        env,
    )?;
    wait_listening(port, Duration::from_secs(20), "the Zenoh router")?;
    Ok(p)
}

/// A running child process.
pub struct Proc {
    /// Short name for messages.
    pub name: String,
    /// Its log file (stdout and stderr).
    pub log: PathBuf,
    child: Option<Child>,
}

impl Proc {
    /// Starts `bin args…` with stdout and stderr appended to `log`.
    pub fn spawn(
        name: &str,
        bin: &Path,
        args: &[String],
        log: &Path,
        env: &[(&str, String)],
    ) -> Result<Proc> {
        if let Some(d) = log.parent() {
            std::fs::create_dir_all(d)?;
        }
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .with_context(|| format!("opening {}", log.display()))?;
        let mut cmd = Command::new(bin);
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(out.try_clone()?)
            .stderr(out);
        for (k, v) in env {
            cmd.env(k, v);
        }
        let child = cmd
            .spawn()
            .with_context(|| format!("starting {name}: {}", bin.display()))?;
        Ok(Proc {
            name: name.into(),
            log: log.to_path_buf(),
            child: Some(child),
        })
    }

    /// The process id.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }

    /// Sends SIGINT (a clean stop).
    pub fn interrupt(&self) {
        if let Some(pid) = self.pid() {
            // SAFETY: kill(2) on our own child's pid has no memory effects.
            unsafe {
                libc::kill(pid as libc::pid_t, libc::SIGINT);
            }
        }
    }

    /// The exit status if it has exited.
    pub fn try_wait(&mut self) -> Result<Option<ExitStatus>> {
        match self.child.as_mut() {
            Some(c) => Ok(c.try_wait()?),
            None => bail!("{} already reaped", self.name),
        }
    }

    /// Waits up to `timeout` for it to exit; kills it after that.
    pub fn wait_for(&mut self, timeout: Duration) -> Result<ExitStatus> {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.try_wait()? {
                self.child = None;
                return Ok(s);
            }
            if t0.elapsed() > timeout {
                let mut c = self.child.take().expect("running");
                let _ = c.kill();
                let s = c.wait()?;
                bail!(
                    "{} did not stop within {:.0} s and was killed ({s}); see {}",
                    self.name,
                    timeout.as_secs_f64(),
                    self.log.display()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Interrupts it and waits up to `timeout`; an error if it fails or must be killed.
    pub fn stop(&mut self, timeout: Duration) -> Result<()> {
        self.interrupt();
        let s = self.wait_for(timeout)?;
        if !s.success() && s.code() != Some(130) {
            bail!("{} exited with {s}; see {}", self.name, self.log.display());
        }
        Ok(())
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A free TCP port on loopback.
pub fn free_port() -> Result<u16> {
    Ok(exo_net::free_loopback_port()?)
}

/// Waits until something accepts TCP connections on `127.0.0.1:port`.
pub fn wait_listening(port: u16, timeout: Duration, what: &str) -> Result<()> {
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if t0.elapsed() > timeout {
            bail!("{what} is not listening on 127.0.0.1:{port} after {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(())
}

/// A sibling binary of this executable (`exo-edge`, `exo-cloud`), or `$EXO_<NAME>_BIN`.
pub fn sibling(name: &str) -> Result<PathBuf> {
    let var = format!("EXO_{}_BIN", name.trim_start_matches("exo-").to_uppercase());
    if let Some(p) = std::env::var_os(&var) {
        return Ok(PathBuf::from(p));
    }
    let me = std::env::current_exe()?;
    let dir = me.parent().context("executable has no folder")?;
    let p = dir.join(name);
    if !p.exists() {
        bail!(
            "{} not found next to {} (build the workspace, or set {var})",
            name,
            me.display()
        );
    }
    Ok(p)
}
