"""The fleet console of a real `exo-cloud serve --http` process with a real agent streaming into
it through a router: `/metrics` parses with the Prometheus client library's own text-format
parser, lists the device, and its ingest counters equal the service's final counters once the
agent has stopped. Needs the workspace binaries (make edge-bin)."""
import json
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

prom = pytest.importorskip("prometheus_client.parser")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from helpers import exo_bin, free_port, wait_port  # noqa: E402


def _metrics(port: int) -> dict:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    out = {}
    for fam in prom.text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_metrics_parse_and_match_the_store(tmp_path):
    zport, hport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    procs = []
    try:
        procs.append(subprocess.Popen([exo_bin("exo-router"), "serve", "--listen", ep],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        wait_port(zport)
        cloud = subprocess.Popen([exo_bin("exo-cloud"), "serve", "--store", str(tmp_path / "store"), "--connect", ep,
                                  "--http", f"127.0.0.1:{hport}"],
                                 stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        procs.append(cloud)
        wait_port(hport)
        agent = subprocess.run(
            [exo_bin("exo-edge"), "run", "--device", "py-02", "--connect", ep, "--spool", str(tmp_path / "spool"),
             "--duration", "20", "--speed", "2", "--report", str(tmp_path / "report.json")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=180)
        assert agent.returncode == 0
        m = _metrics(hport)
        assert m[("exo_devices_known", ())] >= 1
        assert ("exo_device_model_version", (("device", "py-02"), ("fleet", "lab"))) in m
        assert m[("exo_ingest_stored_samples_total", ())] > 0
        before = {k[0]: v for k, v in m.items() if k[0].startswith("exo_ingest_")}
        # The service's own final counters (printed as JSON on a clean stop) are what /metrics said:
        # nothing streams any more.
        cloud.send_signal(signal.SIGINT)
        out, _ = cloud.communicate(timeout=60)
        final = json.loads(out[out.index("{"):])
        for name, v in final.items():
            if name in ("syncs", "compacted_segments", "labelled_sessions", "acks"):
                continue  # the stop itself syncs, compacts and labels
            assert before[f"exo_ingest_{name}_total"] == v, name
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
