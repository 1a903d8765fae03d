"""What the fleet's Python tests share: the workspace binaries, free ports, waiting for a port."""
import os
import socket
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target")) / "debug"


def exo_bin(name: str) -> Path:
    """A workspace binary of the debug build; the test is skipped when it is not built."""
    p = TARGET / name
    if not p.exists():
        pytest.skip(f"{p} is not built (make edge-bin)")
    return p


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float = 30.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise TimeoutError(f"nothing listening on {port}")
