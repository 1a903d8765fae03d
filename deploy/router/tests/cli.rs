//! `exo-router` as its users run it: a real router process on loopback that carries samples
//! between two Zenoh clients and stops cleanly on SIGINT, and `exo-router acl` turning a fleet
//! inventory into a config the router accepts. (These tests are also what makes `cargo test`
//! build the binary the fleet's fault and security tests start.)

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

const BIN: &str = env!("CARGO_BIN_EXE_exo-router");

fn free_port() -> u16 {
    exo_net::free_loopback_port().expect("a free loopback port")
}

/// The router's stderr, line by line, on a thread (so that the test can wait for a line and
/// read the rest after the process ends).
fn stderr_lines(child: &mut Child) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    let err = child.stderr.take().expect("stderr piped");
    std::thread::spawn(move || {
        for line in BufReader::new(err).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

/// Waits until the router says it listens (it prints that once its session is open and its
/// signal handlers are installed; the TCP port alone opens earlier, inside `zenoh::open`), then
/// until the port accepts connections. Returns the lines read so far.
fn wait_listening(port: u16, child: &mut Child, lines: &mpsc::Receiver<String>) -> Vec<String> {
    let t0 = Instant::now();
    let mut seen = Vec::new();
    while !seen.iter().any(|l: &String| l.contains("listening on")) {
        if let Ok(Some(status)) = child.try_wait() {
            panic!("exo-router exited before listening: {status}: {seen:?}");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "exo-router did not say it listens within 20 s: {seen:?}"
        );
        if let Ok(l) = lines.recv_timeout(Duration::from_millis(50)) {
            seen.push(l);
        }
    }
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "exo-router did not listen on {port} within 20 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    seen
}

fn client(endpoint: &str) -> zenoh::Session {
    exo_net::ZenohConfig::client(endpoint)
        .open()
        .expect("a client session through the router")
}

fn interrupt(child: &Child) {
    // SAFETY: kill(2) on our own child's pid has no memory effects.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
}

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn the_router_carries_samples_between_two_clients_and_stops_on_sigint() {
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut router = Killed(
        Command::new(BIN)
            .args(["serve", "--listen", &ep])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("starting exo-router"),
    );
    let lines = stderr_lines(&mut router.0);
    let mut err = wait_listening(port, &mut router.0, &lines);

    let device = client(&ep);
    let cloud = client(&ep);
    let sub = cloud
        .declare_subscriber("exo/clinic-a/d1/imu")
        .wait()
        .unwrap();
    // Both clients are connected only to the router (multicast scouting off, client mode), so
    // every sample that arrives went through it. Keep publishing until the subscription has
    // propagated, then count what arrives.
    let t0 = Instant::now();
    let mut got = Vec::new();
    let mut i = 0u32;
    while got.len() < 5 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "only {} samples arrived through the router in 20 s",
            got.len()
        );
        device
            .put("exo/clinic-a/d1/imu", i.to_le_bytes().to_vec())
            .wait()
            .unwrap();
        i += 1;
        if let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(50)) {
            let b = s.payload().to_bytes();
            got.push(u32::from_le_bytes(b[..4].try_into().unwrap()));
        }
    }
    assert!(
        got.windows(2).all(|w| w[0] < w[1]),
        "samples arrive in order: {got:?}"
    );
    drop(sub);
    device.close().wait().unwrap();
    cloud.close().wait().unwrap();

    interrupt(&router.0);
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = router.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "exo-router did not stop within 20 s of SIGINT"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    // The reader thread ends with the process's stderr.
    err.extend(lines.iter());
    let err = err.join("\n");
    assert!(status.success(), "exo-router exit {status}: {err}");
    assert!(err.contains("listening on"), "{err}");
    assert!(err.contains("exo-router stopping"), "{err}");
}

#[test]
fn acl_turns_the_example_inventory_into_a_config_the_router_accepts() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("router.json5");
    let inventory = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fleet/devices.example.json5");
    let o = Command::new(BIN)
        .args(["acl", "--devices"])
        .arg(&inventory)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(
        text.starts_with("// Generated by `exo-router acl"),
        "{text}"
    );
    let cfg: serde_json::Value = json5::from_str(&text).unwrap();
    let ac = &cfg["access_control"];
    assert_eq!(ac["enabled"], true, "{ac}");
    assert_eq!(ac["default_permission"], "deny", "{ac}");
    // The file is a config the router's own loader accepts.
    zenoh::Config::from_file(&out).expect("the generated config loads as a Zenoh config");
}

#[test]
fn acl_rejects_a_broken_inventory_with_the_file_named() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("devices.json5");
    std::fs::write(
        &bad,
        r#"{ fleet: "clinic-a", cloud_cert_cn: "cloud", devices: [{id: "d/1"}] }"#,
    )
    .unwrap();
    let o = Command::new(BIN)
        .args(["acl", "--devices"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("devices.json5"), "{err}");
}
