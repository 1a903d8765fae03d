//! `exo-router`: the Zenoh router of a site or the cloud, and the access-control rules of a
//! fleet for the router devices connect to.

use anyhow::Result;
use clap::{Parser, Subcommand};
use exo_router::{acl, serve};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "exo-router",
    version,
    about = "The Zenoh router of a site or the cloud, and a fleet's access-control rules"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a Zenoh router (a site router devices connect to, or a cloud router) from a
    /// zenohd-format config file (deploy/zenoh/*.json5); flags override it.
    Serve {
        /// zenohd-format JSON5 config (TLS, mTLS, access control, …).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Endpoint to listen on (repeatable), e.g. tls/0.0.0.0:7447.
        #[arg(long)]
        listen: Vec<String>,
        /// Router to connect to (repeatable): the mesh between site and cloud routers.
        #[arg(long)]
        connect: Vec<String>,
    },
    /// Access-control rules of a fleet for the router devices connect to: each device may put
    /// only on its own streams and subscribe only to its own model, template and ack keys;
    /// only the cloud identity may put models, templates and acks.
    Acl {
        /// Fleet inventory (JSON5: fleet, cloud_cert_cn, devices: [{id, cert_cn}]).
        #[arg(long)]
        devices: PathBuf,
        /// A zenohd config to insert the rules into (its `access_control` is replaced).
        #[arg(long)]
        base: Option<PathBuf>,
        /// Output file (default: stdout).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().cmd {
        Cmd::Serve {
            config,
            listen,
            connect,
        } => {
            serve::run(serve::config(config.as_deref(), &listen, &connect)?)?;
            // The session is closed and everything is said (stderr is unbuffered). The Zenoh
            // runtime's worker threads outlive `main`, and a normal exit runs the C library's
            // exit handlers while they may still touch TLS state: under load that raced into a
            // SIGSEGV after a clean stop. Leave without running them.
            // SAFETY: `_exit` only ends the process; nothing is left to flush or release.
            unsafe { libc::_exit(0) }
        }
        Cmd::Acl { devices, base, out } => acl::run(&devices, base.as_deref(), out.as_deref()),
    }
}
