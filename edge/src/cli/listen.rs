//! `exo-edge listen`: a Zenoh peer that subscribes to the devices' streams and prints message
//! rates, decoding every message (invalid ones are counted); with `--ack` it also
//! acknowledges every `ImuBatch` it has seen in sequence (a stand-in for the cloud's ingest
//! when testing a device on the bench; it stores nothing).

use anyhow::{Context, Result};
use exo_net::ZenohConfig;
use exo_schemas::keys::{parse_device_key, Stream};
use exo_schemas::messages::JsonMessage;
use exo_schemas::{Ack, DeviceStatus, GaitEvent, ImuBatch, JointTarget, PhaseEstimate};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(Default)]
struct Tally {
    per_stream: BTreeMap<String, (u64, u64)>,
    // (fleet, device, session) → next expected seq, and batches seen out of order.
    next_seq: BTreeMap<(String, String, String), u64>,
    gaps: u64,
    duplicates: u64,
    last_status: BTreeMap<String, DeviceStatus>,
}

/// Runs until `seconds` have passed (forever without).
pub fn run(zenoh: ZenohConfig, fleet: &str, ack: bool, seconds: Option<f64>) -> Result<()> {
    let session = zenoh.open()?;
    let sel = format!("exo/{fleet}/*/*");
    let tally = Arc::new(Mutex::new(Tally::default()));
    let t2 = tally.clone();
    let s2 = session.clone();
    let _sub = session
        .declare_subscriber(sel.clone())
        .callback(move |s| {
            let key = s.key_expr().as_str().to_string();
            let bytes = s.payload().to_bytes();
            let Ok((f, d, stream)) = parse_device_key(&key) else {
                return;
            };
            let ok = match stream {
                Stream::Imu => ImuBatch::decode(&bytes)
                    .map(|b| {
                        let mut t = t2.lock().expect("tally");
                        let k = (b.fleet.clone(), b.device.clone(), b.session.clone());
                        let next = t.next_seq.entry(k).or_insert(0);
                        if b.seq == *next {
                            *next += 1;
                        } else if b.seq < *next {
                            t.duplicates += 1;
                        } else {
                            t.gaps += 1;
                        }
                        let acked = *t
                            .next_seq
                            .get(&(b.fleet.clone(), b.device.clone(), b.session.clone()))
                            .unwrap_or(&0);
                        drop(t);
                        if ack && acked > 0 {
                            let a = Ack {
                                fleet: b.fleet.clone(),
                                device: b.device.clone(),
                                session: b.session.clone(),
                                seq: acked - 1,
                            };
                            if let (Ok(key), Ok(bytes)) = (
                                exo_schemas::keys::device_key(&b.fleet, &b.device, Stream::Ack),
                                a.encode(),
                            ) {
                                let _ = s2.put(key, bytes).wait();
                            }
                        }
                    })
                    .is_ok(),
                Stream::Phase => PhaseEstimate::decode(&bytes).is_ok(),
                Stream::Event => GaitEvent::decode(&bytes).is_ok(),
                Stream::Target => JointTarget::decode(&bytes).is_ok(),
                Stream::Status => match DeviceStatus::decode(&bytes) {
                    Ok(st) => {
                        t2.lock()
                            .expect("tally")
                            .last_status
                            .insert(format!("{f}/{d}"), st);
                        true
                    }
                    Err(_) => false,
                },
                _ => return,
            };
            let mut t = t2.lock().expect("tally");
            let e = t.per_stream.entry(stream.suffix().to_string()).or_default();
            if ok {
                e.0 += 1;
            } else {
                e.1 += 1;
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh subscribe: {e}"))?;
    eprintln!(
        "listening on {sel}{}",
        if ack { ", acknowledging batches" } else { "" }
    );
    let start = Instant::now();
    let mut prev: BTreeMap<String, u64> = BTreeMap::new();
    loop {
        std::thread::sleep(Duration::from_secs(5));
        let t = tally.lock().expect("tally");
        let mut line = format!("{:>6.0} s", start.elapsed().as_secs_f64());
        for (k, (ok, bad)) in &t.per_stream {
            let p = prev.insert(k.clone(), *ok).unwrap_or(0);
            line += &format!("  {k} {:.1}/s", (*ok - p) as f64 / 5.0);
            if *bad > 0 {
                line += &format!(" ({bad} invalid)");
            }
        }
        line += &format!("  batch gaps {} duplicates {}", t.gaps, t.duplicates);
        for (dev, st) in &t.last_status {
            line += &format!(
                "\n        {dev}: model v{} p99 {:.0} µs misses {} spool {}",
                st.model_version, st.tick_p99_us, st.deadline_misses, st.spool_depth
            );
        }
        eprintln!("{line}");
        if seconds.is_some_and(|s| start.elapsed().as_secs_f64() >= s) {
            println!(
                "{}",
                serde_json::to_string_pretty(&serde_json::json!({
                    "streams": t.per_stream.iter().map(|(k, v)| (k.clone(), serde_json::json!({"valid": v.0, "invalid": v.1}))).collect::<BTreeMap<_, _>>(),
                    "batch_gaps": t.gaps,
                    "batch_duplicates": t.duplicates,
                    "status": t.last_status,
                }))
                .context("report")?
            );
            break;
        }
    }
    let _ = session.close().wait();
    Ok(())
}
