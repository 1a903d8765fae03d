//! Access-control rules of a fleet, generated from its inventory, for the Zenoh router that
//! devices connect to (Zenoh enforces ACL on the node a peer is directly connected to).
//!
//! Default deny. A device, identified by the common name of its mTLS certificate, may only
//! - put on its own data streams (`imu`, `phase`, `event`, `target`, `status`) and hold its
//!   own liveliness token (`alive`);
//! - subscribe to its own `model`, `template` and `ack` keys, and receive puts on them.
//!
//! The cloud identity may subscribe to every device's data streams and liveliness, put
//! models, templates and acks, and serve `exo/cloud/query/**`; analyst identities may query
//! it. Advanced pub/sub is not used, so no `@adv` keys are needed. Zenoh's ACL is static: a new
//! device means a regenerated config and a router restart (docs in deploy/README.md).

use anyhow::{bail, Context, Result};
use exo_schemas::keys::{self, Stream};
use serde::Deserialize;
use serde_json::{json, Value};
use std::path::Path;

/// The fleet inventory (`deploy/fleet/devices.example.json5`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Inventory {
    /// Fleet id.
    pub fleet: String,
    /// Certificate common name of the cloud service (every ingest shard and worker).
    pub cloud_cert_cn: String,
    /// Certificate common names allowed to run analytics queries.
    #[serde(default)]
    pub analyst_cert_cns: Vec<String>,
    /// The devices.
    pub devices: Vec<Device>,
}

/// One device of the inventory.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Device {
    /// Device id (the key segment).
    pub id: String,
    /// Common name of its certificate (default: the id).
    #[serde(default)]
    pub cert_cn: Option<String>,
}

impl Inventory {
    /// Reads and checks an inventory file.
    pub fn read(path: &Path) -> Result<Inventory> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let inv: Inventory =
            json5::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        inv.check()
            .with_context(|| format!("in {}", path.display()))?;
        Ok(inv)
    }

    /// Ids valid as key segments, no duplicate ids or certificate names.
    pub fn check(&self) -> Result<()> {
        keys::validate_fleet(&self.fleet)?;
        let mut seen = std::collections::BTreeSet::new();
        for d in &self.devices {
            keys::validate_id("device", &d.id).with_context(|| format!("device `{}`", d.id))?;
            if !seen.insert(d.id.clone()) {
                bail!("device `{}` listed twice", d.id);
            }
        }
        let mut cns = std::collections::BTreeSet::new();
        for cn in self
            .devices
            .iter()
            .map(|d| d.cert_cn.clone().unwrap_or_else(|| d.id.clone()))
            .chain([self.cloud_cert_cn.clone()])
            .chain(self.analyst_cert_cns.iter().cloned())
        {
            if !cns.insert(cn.clone()) {
                bail!("certificate common name `{cn}` used twice");
            }
        }
        Ok(())
    }
}

/// Streams a device publishes.
pub const DEVICE_DATA: [Stream; 5] = [
    Stream::Imu,
    Stream::Phase,
    Stream::Event,
    Stream::Target,
    Stream::Status,
];
/// Streams the cloud publishes to a device.
pub const DEVICE_INBOX: [Stream; 3] = [Stream::Model, Stream::Template, Stream::Ack];

fn rule(id: &str, messages: &[&str], flow: &str, key_exprs: Vec<String>) -> Value {
    json!({"id": id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs})
}

/// The `access_control` section for `inv`.
pub fn access_control(inv: &Inventory) -> Result<Value> {
    inv.check()?;
    let f = &inv.fleet;
    let fleet_data: Vec<String> = DEVICE_DATA
        .iter()
        .map(|s| keys::fleet_devices(f, *s))
        .collect::<Result<_, _>>()?;
    let mut rules = vec![];
    let mut subjects = vec![];
    let mut policies = vec![];
    for d in &inv.devices {
        let k = |s: Stream| keys::device_key(f, &d.id, s);
        let data: Vec<String> = DEVICE_DATA
            .iter()
            .map(|s| k(*s))
            .collect::<Result<_, _>>()?;
        let inbox: Vec<String> = DEVICE_INBOX
            .iter()
            .map(|s| k(*s))
            .collect::<Result<_, _>>()?;
        let id = &d.id;
        let r = [
            rule(&format!("{id}-put"), &["put"], "ingress", data),
            rule(
                &format!("{id}-alive"),
                &["liveliness_token"],
                "ingress",
                vec![k(Stream::Alive)?],
            ),
            rule(
                &format!("{id}-subscribe"),
                &["declare_subscriber"],
                "ingress",
                inbox.clone(),
            ),
            rule(&format!("{id}-receive"), &["put"], "egress", inbox),
            // The cloud's subscriptions reach the device, so that its publishers know there is
            // somebody to send to (the cloud subscribes fleet-wide, `exo/<fleet>/*/imu`; a
            // declaration only says that a subscriber exists, it carries no data).
            rule(
                &format!("{id}-interest"),
                &["declare_subscriber"],
                "egress",
                fleet_data.clone(),
            ),
        ];
        policies.push(json!({
            "id": format!("device-{id}"),
            "rules": r.iter().map(|x| x["id"].clone()).collect::<Vec<_>>(),
            "subjects": [format!("subject-{id}")],
        }));
        rules.extend(r);
        subjects.push(json!({
            "id": format!("subject-{id}"),
            "cert_common_names": [d.cert_cn.clone().unwrap_or_else(|| d.id.clone())],
        }));
    }
    let all = |s: Stream| keys::fleet_devices(f, s);
    let data: Vec<String> = DEVICE_DATA
        .iter()
        .map(|s| all(*s))
        .collect::<Result<_, _>>()?;
    let inbox: Vec<String> = DEVICE_INBOX
        .iter()
        .map(|s| all(*s))
        .collect::<Result<_, _>>()?;
    let query = keys::query_space().to_string();
    let cloud = [
        rule(
            "cloud-subscribe",
            &["declare_subscriber"],
            "ingress",
            data.clone(),
        ),
        rule("cloud-receive", &["put"], "egress", data),
        rule(
            "cloud-liveliness",
            &["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            vec![all(Stream::Alive)?],
        ),
        rule(
            "cloud-liveliness-receive",
            &["liveliness_token", "reply"],
            "egress",
            vec![all(Stream::Alive)?],
        ),
        rule("cloud-put", &["put"], "ingress", inbox.clone()),
        rule("cloud-interest", &["declare_subscriber"], "egress", inbox),
        rule(
            "cloud-serve",
            &["declare_queryable", "reply"],
            "ingress",
            vec![query.clone()],
        ),
        rule("cloud-queries", &["query"], "egress", vec![query.clone()]),
    ];
    policies.push(json!({
        "id": "cloud",
        "rules": cloud.iter().map(|x| x["id"].clone()).collect::<Vec<_>>(),
        "subjects": ["subject-cloud"],
    }));
    rules.extend(cloud);
    subjects.push(json!({"id": "subject-cloud", "cert_common_names": [inv.cloud_cert_cn]}));
    if !inv.analyst_cert_cns.is_empty() {
        let a = [
            rule("analyst-query", &["query"], "ingress", vec![query.clone()]),
            rule("analyst-replies", &["reply"], "egress", vec![query.clone()]),
            rule(
                "analyst-queryables",
                &["declare_queryable"],
                "egress",
                vec![query],
            ),
        ];
        policies.push(json!({
            "id": "analysts",
            "rules": a.iter().map(|x| x["id"].clone()).collect::<Vec<_>>(),
            "subjects": ["subject-analysts"],
        }));
        rules.extend(a);
        subjects.push(json!({"id": "subject-analysts", "cert_common_names": inv.analyst_cert_cns}));
    }
    Ok(json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }))
}

/// A router config with the fleet's access control: `base` (a zenohd JSON5 config) with its
/// `access_control` replaced, checked by Zenoh's own config parser.
pub fn router_config(inv: &Inventory, base: Option<&Path>) -> Result<Value> {
    let mut cfg: Value = match base {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            json5::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => json!({"mode": "router"}),
    };
    let Some(obj) = cfg.as_object_mut() else {
        bail!("the base config is not a JSON object");
    };
    obj.insert("access_control".into(), access_control(inv)?);
    zenoh::Config::from_json5(&cfg.to_string())
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("the generated config does not parse as a Zenoh config")?;
    Ok(cfg)
}

/// `exo-router acl`.
pub fn run(devices: &Path, base: Option<&Path>, out: Option<&Path>) -> Result<()> {
    let inv = Inventory::read(devices)?;
    let cfg = router_config(&inv, base)?;
    let text = format!(
        "// Generated by `exo-router acl --devices {}`: do not edit; regenerate.\n{}\n",
        devices.display(),
        serde_json::to_string_pretty(&cfg)?
    );
    match out {
        Some(p) => {
            std::fs::write(p, text).with_context(|| format!("writing {}", p.display()))?;
            eprintln!(
                "{}: access control for {} devices of fleet {}",
                p.display(),
                inv.devices.len(),
                inv.fleet
            );
        }
        None => print!("{text}"),
    }
    Ok(())
}
