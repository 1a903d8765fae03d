//! Zenoh as every exo process configures it: the `zenoh` section of the agent's and the cloud's
//! config files ([`ZenohConfig`]), the one way a key of a Zenoh config is set ([`set`]), and
//! opening a session from either ([`open`]).
//!
//! The router (`exo-router serve`) starts from a `zenohd`-format file and overrides keys with
//! [`set`]; the agent and the cloud start from [`ZenohConfig`], whose fields override the
//! optional full config file it names. Nothing here knows a message or a key expression: those
//! are `exo-schemas`'.

#![warn(missing_docs)]

use std::path::PathBuf;
use zenoh::Wait;

/// What went wrong setting up Zenoh.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// The full config file named by `config_file` could not be read or parsed.
    #[error("zenoh config file {path}: {reason}")]
    File {
        /// The file.
        path: PathBuf,
        /// Zenoh's reason.
        reason: String,
    },
    /// A key could not be set to a value (unknown key, wrong type, invalid endpoint, …).
    #[error("zenoh config {key} = {value}: {reason}")]
    Key {
        /// The config key (`connect/endpoints`, …).
        key: String,
        /// The JSON5 value it was set to.
        value: String,
        /// Zenoh's reason.
        reason: String,
    },
    /// The session could not be opened.
    #[error("opening the zenoh session: {0}")]
    Open(String),
}

/// The `zenoh` section of the agent's and the cloud's configuration (JSON5).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohConfig {
    /// `peer`, `client` or `router`.
    pub mode: String,
    /// Endpoints to connect to (e.g. the site router `tcp/10.0.0.2:7447`).
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// Multicast scouting (off by default: explicit endpoints).
    pub multicast_scouting: bool,
    /// A full Zenoh config file (JSON5: TLS, ACL, …) applied first; the fields above override it.
    pub config_file: Option<PathBuf>,
    /// Seconds between the agent's attempts to open its session while it cannot be opened (the
    /// agent keeps estimating and spooling meanwhile; the cloud opens once at start).
    pub retry_s: f64,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        ZenohConfig {
            mode: "peer".into(),
            connect: vec![],
            listen: vec![],
            multicast_scouting: false,
            config_file: None,
            retry_s: 2.0,
        }
    }
}

impl ZenohConfig {
    /// A client of one router (or peer) at `endpoint`, no scouting.
    pub fn client(endpoint: &str) -> ZenohConfig {
        ZenohConfig {
            mode: "client".into(),
            connect: vec![endpoint.to_string()],
            ..Default::default()
        }
    }

    /// The Zenoh config: the file first (if any), then `mode`, multicast scouting, and the
    /// endpoints that are given.
    pub fn build(&self) -> Result<zenoh::Config, NetError> {
        let mut c = match &self.config_file {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| NetError::File {
                path: p.clone(),
                reason: e.to_string(),
            })?,
            None => zenoh::Config::default(),
        };
        set(&mut c, "mode", &self.mode)?;
        set(
            &mut c,
            "scouting/multicast/enabled",
            &self.multicast_scouting,
        )?;
        if !self.connect.is_empty() {
            set(&mut c, "connect/endpoints", &self.connect)?;
        }
        if !self.listen.is_empty() {
            set(&mut c, "listen/endpoints", &self.listen)?;
        }
        Ok(c)
    }

    /// Builds the config and opens a session with it (blocking).
    pub fn open(&self) -> Result<zenoh::Session, NetError> {
        open(self.build()?)
    }
}

/// Sets `key` of a Zenoh config to `value` (serialised as JSON, which is JSON5).
pub fn set(
    c: &mut zenoh::Config,
    key: &str,
    value: &impl serde::Serialize,
) -> Result<(), NetError> {
    let v = serde_json::to_string(value).map_err(|e| NetError::Key {
        key: key.into(),
        value: "?".into(),
        reason: e.to_string(),
    })?;
    c.insert_json5(key, &v).map_err(|e| NetError::Key {
        key: key.into(),
        value: v.clone(),
        reason: e.to_string(),
    })
}

/// A TCP port on loopback that was free a moment ago (bound, then released: the caller uses it
/// at once, for a router or a peer it starts itself).
pub fn free_loopback_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// The TCP endpoint `tcp/127.0.0.1:{port}`.
pub fn loopback(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Opens a session (blocking), the error as a [`NetError`].
pub fn open(c: zenoh::Config) -> Result<zenoh::Session, NetError> {
    zenoh::open(c)
        .wait()
        .map_err(|e| NetError::Open(e.to_string()))
}
