"""A Python client of an exo fleet: subscribe to live device streams over Zenoh and decode them.

`ImuBatch` payloads are Arrow IPC streams (one record batch: `t_s` float64 then one float32
column per channel of the layout; the ids, seq, rate and layout in the schema metadata, keys
`exo.*`); the other streams are versioned JSON envelopes. See docs/wire-format in schemas/.

    python deploy/clients/python/exo_client.py --connect tcp/127.0.0.1:7447 --fleet demo \
        --device exo-01 --count 5

Needs `eclipse-zenoh` and `pyarrow` (both in the project's venv).
"""
from __future__ import annotations

import argparse
import json
import queue
import sys
import time

import pyarrow as pa
import pyarrow.ipc as ipc

IMU_KIND = "ImuBatch"


class DecodeError(ValueError):
    """A payload that is not what its key says."""


def decode_imu_batch(payload: bytes) -> dict:
    """Decodes an `ImuBatch` payload into a dict: ids, seq, rate, layout and a pyarrow Table."""
    try:
        reader = ipc.open_stream(pa.py_buffer(payload))
        table = reader.read_all()
    except pa.ArrowInvalid as e:
        raise DecodeError(f"not an Arrow IPC stream: {e}") from e
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    if meta.get("exo.kind") != IMU_KIND:
        raise DecodeError(f"kind is {meta.get('exo.kind')!r}, not {IMU_KIND}")
    if table.num_columns < 2 or table.schema.field(0).name != "t_s":
        raise DecodeError("the first column must be t_s")
    return {
        "fleet": meta["exo.fleet"],
        "device": meta["exo.device"],
        "session": meta["exo.session"],
        "seq": int(meta["exo.seq"]),
        "sample_rate_hz": float(meta["exo.sample_rate_hz"]),
        "layout": meta["exo.layout"],
        "version": int(meta["exo.v"]),
        "table": table,
    }


def decode_json(payload: bytes) -> dict:
    """Decodes a JSON envelope (PhaseEstimate, GaitEvent, DeviceStatus, ...)."""
    return json.loads(payload)


def open_session(connect: list[str]):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def imu_batches(session, fleet: str, device: str, count: int, timeout_s: float = 30.0) -> list[dict]:
    """The next `count` ImuBatches of one device."""
    q: queue.Queue = queue.Queue()
    key = f"exo/{fleet}/{device}/imu"
    sub = session.declare_subscriber(key, lambda s: q.put(s.payload.to_bytes()))
    out = []
    deadline = time.monotonic() + timeout_s
    try:
        while len(out) < count:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{len(out)} of {count} batches on {key} within {timeout_s} s")
            try:
                out.append(decode_imu_batch(q.get(timeout=left)))
            except queue.Empty:
                continue
    finally:
        sub.undeclare()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", action="append", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--fleet", required=True)
    p.add_argument("--device", required=True)
    p.add_argument("--count", type=int, default=10)
    a = p.parse_args(argv)
    with open_session(a.connect) as s:
        for b in imu_batches(s, a.fleet, a.device, a.count):
            t = b["table"]
            print(f"{b['device']} {b['session']} seq {b['seq']}: {t.num_rows} samples × "
                  f"{t.num_columns - 1} channels ({b['layout']}, {b['sample_rate_hz']} Hz), "
                  f"t {t.column('t_s')[0].as_py():.2f}–{t.column('t_s')[-1].as_py():.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
