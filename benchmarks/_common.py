"""Shared helpers of the benchmarks: what machine ran them, and writing their JSON results.

Every benchmark writes one JSON file under ``benchmarks/results/`` (or ``--out``) holding its
numbers plus ``command``, ``date`` and ``machine``, so a result can be traced to how it was made.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


def machine_info() -> dict[str, Any]:
    """CPU, cores (and those this process may use), memory, load, Python and library versions."""
    info: dict[str, Any] = {"platform": platform.platform(), "python": platform.python_version(),
                            "cpu": _cpu_model(), "cpu_count": os.cpu_count()}
    if hasattr(os, "uname"):
        info["uname"] = " ".join(os.uname())  # as `uname -a` prints it
    if hasattr(os, "sched_getaffinity"):
        info["cpus_usable"] = len(os.sched_getaffinity(0))
    if hasattr(os, "getloadavg"):
        info["loadavg_1_5_15"] = [round(x, 2) for x in os.getloadavg()]  # contention from other users
    try:
        import psutil

        info["memory_gb"] = round(psutil.virtual_memory().total / 2**30, 1)
    except ImportError:
        pass
    for mod in ("numpy", "torch", "metadrive", "ray"):
        m = sys.modules.get(mod)
        if m is not None:
            info[mod] = getattr(m, "__version__", "?")
    return info


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def provenance() -> dict[str, str]:
    """The command line that runs this benchmark and the UTC date now: what every result records."""
    return {"command": " ".join([Path(sys.executable).name, *sys.argv]),
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}


def write_result(name: str, data: dict[str, Any], out: str | None = None) -> Path:
    """Write ``data`` plus command, date and machine as JSON.

    Args:
        name: file stem under ``benchmarks/results/`` (used when ``out`` is None).
        data: the benchmark's numbers (JSON-serialisable; numpy scalars are converted).
        out: explicit output path.

    Returns:
        The path written.
    """
    path = Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"benchmark": name, **provenance(), "machine": machine_info(), **data}
    path.write_text(json.dumps(record, indent=2, default=_plain) + "\n")
    return path


def _plain(obj: Any) -> Any:
    if hasattr(obj, "item"):
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)
