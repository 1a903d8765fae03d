//! The shared Zenoh configuration: config-file fields, overrides, and typed errors.

use exo_net::{NetError, ZenohConfig};

#[test]
fn the_fields_override_the_file_and_unknown_fields_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("z.json5");
    std::fs::write(
        &f,
        r#"{ mode: "client", connect: { endpoints: ["tcp/10.0.0.9:7447"] } }"#,
    )
    .unwrap();
    let zc: ZenohConfig = json5::from_str(&format!(
        r#"{{ connect: ["tcp/127.0.0.1:7447"], config_file: "{}" }}"#,
        f.display()
    ))
    .unwrap();
    assert_eq!(zc.mode, "peer");
    assert_eq!(zc.retry_s, 2.0);
    let c = zc.build().unwrap();
    assert_eq!(c.get_json("mode").unwrap(), r#""peer""#);
    assert_eq!(
        c.get_json("connect/endpoints").unwrap(),
        r#"["tcp/127.0.0.1:7447"]"#
    );
    assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
    assert!(json5::from_str::<ZenohConfig>(r#"{ mdoe: "peer" }"#).is_err());
}

#[test]
fn a_bad_file_or_endpoint_is_a_typed_error_naming_it() {
    let missing = ZenohConfig {
        config_file: Some("/nonexistent/z.json5".into()),
        ..Default::default()
    };
    match missing.build() {
        Err(NetError::File { path, .. }) => assert!(path.ends_with("z.json5")),
        other => panic!("{other:?}"),
    }
    let bad = ZenohConfig {
        mode: "satellite".into(),
        ..Default::default()
    };
    match bad.build() {
        Err(e @ NetError::Key { .. }) => assert!(e.to_string().contains("mode"), "{e}"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_client_and_a_listening_peer_meet_on_loopback() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let peer = ZenohConfig {
        listen: vec![ep.clone()],
        ..Default::default()
    }
    .open()
    .unwrap();
    let client = ZenohConfig::client(&ep).open().unwrap();
    assert_ne!(peer.zid(), client.zid());
}
