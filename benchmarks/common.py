"""Shared helpers of the benchmark scripts: timing, machine description, peak memory, JSON metadata."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils.benchmark import Timer

ROOT = Path(__file__).resolve().parents[1]


def machine() -> str:
    """CPU model as `lscpu` names it, and the core count."""
    model = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


def commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT, check=False
        )
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def metadata(device: str, **extra: object) -> dict:
    """What every benchmark JSON records: commit, machine, device, versions, and `extra` (sizes, dtype)."""
    return {
        "commit": commit(),
        "machine": machine(),
        "device": device if device != "cuda" else f"cuda ({torch.cuda.get_device_name()})",
        "torch": torch.__version__,
        "python": platform.python_version(),
        "threads": torch.get_num_threads(),
        **extra,
    }


def time_ms(fn: Callable[[], object], min_run_time: float = 0.5, cuda: bool = False) -> dict:
    """Median and IQR in ms of `fn()` by torch.utils.benchmark.Timer.blocked_autorange (after one warm-up)."""
    fn()
    if cuda:
        torch.cuda.synchronize()
    m = Timer(stmt="fn()", globals={"fn": fn}).blocked_autorange(min_run_time=min_run_time)
    return {"median_ms": m.median * 1e3, "iqr_ms": m.iqr * 1e3, "runs": len(m.times) * m.number_per_run}


def rss_bytes() -> tuple[int, int]:
    """(current RSS, peak RSS since the last `reset_peak_rss`) of this process, bytes (Linux /proc)."""
    fields = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                fields[key] = int(value.split()[0]) * 1024
    return fields["VmRSS"], fields["VmHWM"]


def reset_peak_rss() -> bool:
    """Reset the kernel's RSS high-water mark (writing 5 to /proc/self/clear_refs); False if not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_extra_bytes(fn: Callable[[], object]) -> int | None:
    """Peak RSS growth while `fn()` runs (its result kept alive until the peak is read), bytes.

    torch's CPU allocator is invisible to tracemalloc, so the process high-water mark is used; call
    this in a fresh process after a warm-up call (compilation and lazy imports excluded).
    """
    if not reset_peak_rss():
        return None
    before, _ = rss_bytes()
    result = fn()
    _, peak = rss_bytes()
    del result
    return max(0, peak - before)


def run_json_subprocess(args: list[str], timeout: float = 300) -> dict:
    """Run `python <args>` in a fresh process and parse the JSON object it prints last."""
    out = subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])
