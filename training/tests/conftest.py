import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def exo_edge() -> Path:
    p = Path(os.environ.get("EXO_EDGE", ROOT / "target" / "debug" / "exo-edge"))
    if not p.exists():
        pytest.skip(f"{p} not built (make test builds it; or set EXO_EDGE)")
    return p


def exo_data() -> Path:
    """The data tools' binary (`exo-data`, `sim/`): next to `$EXO_EDGE` when that is set."""
    default = ROOT / "target" / "debug" / "exo-data"
    if "EXO_DATA" in os.environ:
        p = Path(os.environ["EXO_DATA"])
    elif "EXO_EDGE" in os.environ:
        p = Path(os.environ["EXO_EDGE"]).with_name("exo-data")
    else:
        p = default
    if not p.exists():
        pytest.skip(f"{p} not built (make test builds it; or set EXO_DATA)")
    return p


def simulate(out: Path, layout: str, subjects: int, minutes: float, seed: int, rate: int = 100) -> Path:
    subprocess.run([str(exo_data()), "simulate", "--layout", layout, "--subjects", str(subjects),
                    "--minutes", str(minutes), "--seed", str(seed), "--rate", str(rate),
                    "--session-minutes", str(minutes), "--out", str(out)],
                   check=True, capture_output=True)
    return out


@pytest.fixture(scope="session")
def sim_hipexo(tmp_path_factory):
    """6 simulated hipexo10 subjects × 1.5 min at 100 Hz."""
    return simulate(tmp_path_factory.mktemp("sim_hipexo"), "hipexo10", 6, 1.5, 11)


@pytest.fixture(scope="session")
def sim005_table(sim_hipexo):
    """One wearer's stored walking (`sim_hipexo`'s SIM005) as the Arrow table the cloud hands to
    `api.fine_tune`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((sim_hipexo / "subject=SIM005").glob("session=*/*.parquet"))
    return pa.concat_tables([pq.read_table(f) for f in files])
