//! Key expressions of the fleet, as functions, and validation of the ids inside them.
//!
//! | key | publisher | payload |
//! |---|---|---|
//! | `exo/{fleet}/{device}/imu` | device | [`ImuBatch`](crate::ImuBatch) (Arrow IPC) |
//! | `exo/{fleet}/{device}/phase` | device | [`PhaseEstimate`](crate::PhaseEstimate) (JSON) |
//! | `exo/{fleet}/{device}/event` | device | [`GaitEvent`](crate::GaitEvent) (JSON) |
//! | `exo/{fleet}/{device}/target` | device | [`JointTarget`](crate::JointTarget) (JSON) |
//! | `exo/{fleet}/{device}/status` | device | [`DeviceStatus`](crate::DeviceStatus) (JSON) |
//! | `exo/{fleet}/{device}/alive` | device | liveliness token |
//! | `exo/{fleet}/{device}/ack` | cloud | [`Ack`](crate::Ack) (JSON) |
//! | `exo/{fleet}/{device}/model` | cloud | [`ModelUpdate`](crate::ModelUpdate) (framed) |
//! | `exo/{fleet}/{device}/template` | cloud | [`TrajectoryTemplate`](crate::TrajectoryTemplate) (JSON) |
//! | `exo/cloud/query/**` | cloud (queryable) | JSON or Arrow IPC |
//!
//! The fleet id `cloud` is reserved so that device keys never overlap the query space.

use crate::SchemaError;

/// Root of every key.
pub const ROOT: &str = "exo";
/// Longest accepted id.
pub const MAX_ID_LEN: usize = 64;
/// Fleet ids that cannot be used.
pub const RESERVED_FLEETS: [&str; 1] = ["cloud"];

/// The per-device streams and control channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stream {
    /// Raw sample batches.
    Imu,
    /// Phase estimates.
    Phase,
    /// Gait events.
    Event,
    /// Planned joint angles.
    Target,
    /// Heartbeat.
    Status,
    /// Liveliness token.
    Alive,
    /// Acknowledgements from the cloud.
    Ack,
    /// Model updates from the cloud.
    Model,
    /// Trajectory templates from the cloud.
    Template,
}

impl Stream {
    /// All streams.
    pub const ALL: [Stream; 9] = [
        Stream::Imu,
        Stream::Phase,
        Stream::Event,
        Stream::Target,
        Stream::Status,
        Stream::Alive,
        Stream::Ack,
        Stream::Model,
        Stream::Template,
    ];

    /// Last chunk of the key.
    pub fn suffix(self) -> &'static str {
        match self {
            Stream::Imu => "imu",
            Stream::Phase => "phase",
            Stream::Event => "event",
            Stream::Target => "target",
            Stream::Status => "status",
            Stream::Alive => "alive",
            Stream::Ack => "ack",
            Stream::Model => "model",
            Stream::Template => "template",
        }
    }

    /// Whether the device (rather than the cloud) publishes it.
    pub fn published_by_device(self) -> bool {
        matches!(
            self,
            Stream::Imu
                | Stream::Phase
                | Stream::Event
                | Stream::Target
                | Stream::Status
                | Stream::Alive
        )
    }
}

/// Checks an id used as one key chunk: 1–64 of `[A-Za-z0-9_.-]`, not `.`/`..`.
pub fn validate_id(what: &'static str, id: &str) -> Result<(), SchemaError> {
    let bad = |reason| SchemaError::BadId {
        what,
        id: id.chars().take(80).collect(),
        reason,
    };
    if id.is_empty() {
        return Err(bad("empty"));
    }
    if id.len() > MAX_ID_LEN {
        return Err(bad("longer than 64 bytes"));
    }
    if id == "." || id == ".." {
        return Err(bad("reserved name"));
    }
    if !id
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
    {
        return Err(bad(
            "only ASCII letters, digits, '_', '-' and '.' are allowed (no '*', '$', '/', '@', '?', '#')",
        ));
    }
    Ok(())
}

/// Checks a fleet id: a valid id that is not reserved.
pub fn validate_fleet(fleet: &str) -> Result<(), SchemaError> {
    validate_id("fleet", fleet)?;
    if RESERVED_FLEETS.contains(&fleet) {
        return Err(SchemaError::BadId {
            what: "fleet",
            id: fleet.to_string(),
            reason: "reserved fleet name",
        });
    }
    Ok(())
}

/// Checks the fleet, device and session ids a session's message carries.
pub fn validate_origin(fleet: &str, device: &str, session: &str) -> Result<(), SchemaError> {
    validate_fleet(fleet)?;
    validate_id("device", device)?;
    validate_id("session", session)
}

/// `exo/{fleet}/{device}/{stream}` for one device.
pub fn device_key(fleet: &str, device: &str, stream: Stream) -> Result<String, SchemaError> {
    validate_fleet(fleet)?;
    validate_id("device", device)?;
    Ok(format!("{ROOT}/{fleet}/{device}/{}", stream.suffix()))
}

/// `exo/*/*/{stream}`: the stream of every device of every fleet (what the cloud subscribes to).
pub fn all_devices(stream: Stream) -> String {
    format!("{ROOT}/*/*/{}", stream.suffix())
}

/// `exo/{fleet}/*/{stream}`: the stream of every device of one fleet (an ingest shard).
pub fn fleet_devices(fleet: &str, stream: Stream) -> Result<String, SchemaError> {
    validate_fleet(fleet)?;
    Ok(format!("{ROOT}/{fleet}/*/{}", stream.suffix()))
}

/// `exo/cloud/query/**`: the analytics queryable.
pub fn query_space() -> &'static str {
    "exo/cloud/query/**"
}

/// `exo/cloud/query/{name}` for one built-in query.
pub fn query_key(name: &str) -> Result<String, SchemaError> {
    validate_id("query", name)?;
    Ok(format!("{ROOT}/cloud/query/{name}"))
}

/// Splits a concrete device key into (fleet, device, stream), validating each chunk.
pub fn parse_device_key(key: &str) -> Result<(&str, &str, Stream), SchemaError> {
    let mut it = key.split('/');
    let bad = |reason: String| SchemaError::Invalid {
        field: "key",
        reason,
    };
    let (root, fleet, device, suffix) = match (it.next(), it.next(), it.next(), it.next()) {
        (Some(r), Some(f), Some(d), Some(s)) => (r, f, d, s),
        _ => return Err(bad(format!("`{key}` is not exo/<fleet>/<device>/<stream>"))),
    };
    if root != ROOT || it.next().is_some() {
        return Err(bad(format!("`{key}` is not exo/<fleet>/<device>/<stream>")));
    }
    validate_fleet(fleet)?;
    validate_id("device", device)?;
    let stream = Stream::ALL
        .into_iter()
        .find(|s| s.suffix() == suffix)
        .ok_or_else(|| bad(format!("unknown stream `{suffix}`")))?;
    Ok((fleet, device, stream))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_built_and_parsed() {
        let k = device_key("clinic-a", "exo-007", Stream::Imu).unwrap();
        assert_eq!(k, "exo/clinic-a/exo-007/imu");
        assert_eq!(
            parse_device_key(&k).unwrap(),
            ("clinic-a", "exo-007", Stream::Imu)
        );
        assert_eq!(all_devices(Stream::Status), "exo/*/*/status");
    }

    #[test]
    fn reserved_and_wildcard_ids_are_refused() {
        for bad in ["", "*", "a*b", "$x", "a/b", "@adv", "q?", "#", "..", "x y"] {
            assert!(validate_id("device", bad).is_err(), "{bad:?} accepted");
        }
        assert!(validate_fleet("cloud").is_err());
        assert!(device_key("f", &"d".repeat(65), Stream::Imu).is_err());
        assert!(parse_device_key("exo/f/d/imu/extra").is_err());
        assert!(parse_device_key("exo/f//imu").is_err());
        assert!(parse_device_key("exo/f/d/nope").is_err());
    }
}
