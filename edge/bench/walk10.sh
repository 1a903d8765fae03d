#!/usr/bin/env bash
# Benchmark: a 10-minute simulated walk at 100 Hz in real time through the agent with the
# committed base model, publishing everything over Zenoh to a listening, acknowledging peer
# (`exo-edge listen --ack`). Writes out/bench/walk10/{report.json,listen.json,summary.md}.
# Run from the repository root after `make edge-bin`. MINUTES=1 for a short run; STREAM=false
# runs the model's whole graph every tick (no streaming embedding), for comparison; MODEL=DIR
# walks with another exported model folder (model.onnx + manifest.json), e.g. the `paper`
# preset's export.
set -euo pipefail
exe=${EXO_EDGE:-target/debug/exo-edge}
minutes=${MINUTES:-10}
stream=${STREAM:-true}
model=${MODEL:-edge/models/base-hipexo10}
out=out/bench/walk10
rm -rf "$out" && mkdir -p "$out"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
"$exe" keys gen --out "$out/keys" >/dev/null
"$exe" keys sign-model --key "$out/keys/fleet.key" --model "$model" --out "$out/model" >/dev/null
cat > "$out/agent.json5" <<CFG
{
  fleet: "bench", device: "walk10",
  source: { kind: "sim", layout: "hipexo10", rate_hz: 100, seed: 7, subject: 0, minutes: $minutes, looping: false },
  model: "$out/model",
  fleet_public_key_file: "$out/keys/fleet.pub",
  speed: 1.0,
  rt_priority: 80,
  lock_memory: true,
  stream_embedding: $stream,
  zenoh: { connect: ["tcp/127.0.0.1:$port"] },
  spool: { dir: "$out/spool" },
}
CFG
secs=$(python3 -c "print(int($minutes*60+20))")
"$exe" listen --fleet bench --listen "tcp/127.0.0.1:$port" --ack --seconds "$secs" > "$out/listen.json" 2> "$out/listen.log" &
lp=$!
sleep 2
# Steal time (the 8th value of /proc/stat's `cpu` line, in USER_HZ = 1/100 s): time the
# virtual CPUs were ready to run but the host ran something else.
steal0=$(awk '/^cpu /{print $9}' /proc/stat)
"$exe" run --config "$out/agent.json5" --report "$out/report.json" 2> "$out/agent.log"
steal1=$(awk '/^cpu /{print $9}' /proc/stat)
wait $lp
python3 - "$out" "$((steal1 - steal0))" <<'PY'
import json, sys
out = sys.argv[1]
steal_s = int(sys.argv[2]) / 100
r = json.load(open(f"{out}/report.json")); l = json.load(open(f"{out}/listen.json"))
s = r["status"]; rt = r["rt"]
md = f"""| ticks | deadline misses (thread not run; worst: wall / CPU µs at tick) | late starts | queue full | tick p50 / p99 / max µs (last 10 s) | model ticks | batches published / acked | listener: batches, gaps, duplicates | spool depth at end | steal time, both vCPUs | loop ticks calling the system allocator (last) | memory locked |
|---|---|---|---|---|---|---|---|---|---|---|---|
| {rt['ticks']} | {rt['deadline_misses']} ({rt['misses_not_run']}; {rt['worst_miss_us']:.0f} / {rt['worst_miss_cpu_us']:.0f} at {rt['worst_miss_tick']}) | {rt['late_starts']} | {rt['queue_full']} | {s['tick_p50_us']:.0f} / {s['tick_p99_us']:.0f} / {s['tick_max_us']:.0f} | {rt['counters']['model_ticks']} | {s['counters']['batches_published']} / {s['counters']['spool_acked']} | {l['streams'].get('imu',{}).get('valid',0)}, {l['batch_gaps']}, {l['batch_duplicates']} | {s['spool_depth']} | {steal_s:.2f} s | {rt['alloc_ticks']} ({rt['alloc_last_tick']}) | {rt['memory_locked']} |
"""
open(f"{out}/summary.md", "w").write(md)
print(md)
PY
