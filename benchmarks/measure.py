"""What the benchmark scripts share: the machine they ran on, and peak memory from /proc (Linux)."""

from __future__ import annotations

import gc
import json
import os
import platform
import re
import subprocess
import sys
from pathlib import Path

import torch


def machine() -> str:
    """CPU model, cores, RAM, Python and torch versions, in one line."""
    cpu = platform.processor() or platform.machine()
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    ram = int(re.search(r"MemTotal:\s+(\d+) kB", Path("/proc/meminfo").read_text()).group(1)) / 2**20
    return (f"{cpu}, {len(os.sched_getaffinity(0))} cores, {ram:.0f} GiB RAM, Python {platform.python_version()}, "
            f"torch {torch.__version__}")


def _status_mb(key: str) -> float:
    text = Path("/proc/self/status").read_text()
    return int(re.search(rf"^{key}:\s+(\d+) kB", text, re.M).group(1)) / 1024


def reset_peak() -> float:
    """Forget the peak resident set so far; return the resident set now (MB)."""
    gc.collect()
    Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current VmRSS
    return _status_mb("VmRSS")


def peak_mb() -> float:
    """Peak resident set since the last `reset_peak` (MB)."""
    return _status_mb("VmHWM")


def in_child(script: str, *args: str) -> dict:
    """Run `python SCRIPT --child ARGS...` in a fresh process, so that no memory is reused from an
    earlier measurement, and return the JSON object its last line prints; {"error": ...} when it
    fails (the exit status or signal, and its last line of stderr)."""
    done = subprocess.run([sys.executable, script, *args], capture_output=True, text=True, cwd=Path(script).parent.parent)
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        why = f"signal {-done.returncode}" if done.returncode < 0 else f"exit {done.returncode}"
        return {"error": f"failed ({why}): {done.stderr.strip().splitlines()[-1:] or ''}"}
    return json.loads(lines[-1])
