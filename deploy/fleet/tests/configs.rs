//! Every committed deployment file parses with the program that reads it, and the ACL
//! generated from the example inventory is a valid Zenoh config with one policy per identity.

use exo_router::acl::{access_control, router_config, Inventory};
use std::path::{Path, PathBuf};

fn deploy(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(p)
}

#[test]
fn the_deployment_files_parse() {
    for f in [
        "zenoh/site-router.json5",
        "zenoh/cloud-router.json5",
        "zenoh/device.json5",
        "zenoh/cloud-client.json5",
    ] {
        zenoh::Config::from_file(deploy(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
    let a = exo_edge::agent::AgentConfig::read(&deploy("edge/agent.json5")).unwrap();
    assert_eq!(a.rt_priority, Some(80));
    assert!(a.lock_memory);
    assert!(a.require_signed_model);
    for s in ["a", "b"] {
        let c =
            exo_cloud::service::CloudConfig::from_file(&deploy(&format!("cloud/shard-{s}.json5")))
                .unwrap();
        assert_eq!(c.subscribe, vec![format!("exo/clinic-{s}/*")]);
        assert!(c.finetune.enabled);
    }
}

#[test]
fn the_acl_of_the_example_inventory() {
    let inv = Inventory::read(&deploy("fleet/devices.example.json5")).unwrap();
    let acl = access_control(&inv).unwrap();
    assert_eq!(acl["default_permission"], "deny");
    let policies = acl["policies"].as_array().unwrap();
    // One per device, the cloud and the analysts.
    assert_eq!(policies.len(), inv.devices.len() + 2);
    // A device's put rule names exactly its own data keys.
    let rules = acl["rules"].as_array().unwrap();
    let put = rules.iter().find(|r| r["id"] == "exo-02-put").unwrap();
    let keys: Vec<&str> = put["key_exprs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_str().unwrap())
        .collect();
    assert!(
        keys.iter().all(|k| k.starts_with("exo/clinic-a/exo-02/")),
        "{keys:?}"
    );
    assert!(keys.contains(&"exo/clinic-a/exo-02/imu"));
    assert!(!keys.iter().any(|k| k.ends_with("/model")));
    // Only the cloud may put models.
    let model_putters: Vec<&str> = rules
        .iter()
        .filter(|r| {
            r["flows"][0] == "ingress"
                && r["messages"].as_array().unwrap().iter().any(|m| m == "put")
                && r["key_exprs"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|k| k.as_str().unwrap().ends_with("/model"))
        })
        .map(|r| r["id"].as_str().unwrap())
        .collect();
    assert_eq!(model_putters, vec!["cloud-put"]);
    // Inserted into the committed site-router config, Zenoh accepts it.
    router_config(&inv, Some(&deploy("zenoh/site-router.json5"))).unwrap();
    // A duplicate device is refused with its name.
    let mut bad = inv.clone();
    bad.devices.push(bad.devices[0].clone());
    let e = access_control(&bad).unwrap_err().to_string();
    assert!(e.contains("exo-01"), "{e}");
}
