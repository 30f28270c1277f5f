"""Small helpers shared by the demo job and the benchmarks: log parsing, intervals, plots."""

from __future__ import annotations

import json
import math
import platform
import re
from pathlib import Path

_TRAIN_LINE = re.compile(r"\bstep:(\d+[KMB]?)\s.*?\bloss:([0-9.eE+-]+)")
_METRIC = re.compile(r"\b([a-z_]+):([0-9.eE+-]+)")


def _parse_count(s: str) -> int:
    mult = {"K": 1_000, "M": 1_000_000, "B": 1_000_000_000}
    return int(float(s[:-1]) * mult[s[-1]]) if s[-1] in mult else int(s)


def parse_train_log(text: str) -> list[dict[str, float]]:
    """The periodic ``step:... loss:... meanflow_loss:...`` lines of ``lerobot-train`` as dicts."""
    rows = []
    for line in text.splitlines():
        m = _TRAIN_LINE.search(line)
        if not m:
            continue
        row = {"step": float(_parse_count(m.group(1)))}
        for key, val in _METRIC.findall(line[m.start():]):
            if key != "step":
                try:
                    row[key] = float(val)
                except ValueError:
                    continue
        rows.append(row)
    return rows


def cpu_model() -> str:
    """The CPU's model name (for benchmark headers)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (in [0, 1])."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def read_eval_info(eval_dir: Path) -> dict:
    """Success rate, return and episode count from a ``lerobot-eval`` output folder."""
    info = json.loads((Path(eval_dir) / "eval_info.json").read_text())
    overall = info.get("overall", info.get("aggregated", {}))
    per_ep = info.get("per_episode") or []
    successes = [bool(e.get("success")) for e in per_ep if "success" in e]
    n = len(successes) or int(overall.get("n_episodes", 0))
    k = sum(successes) if successes else round(overall.get("pc_success", 0.0) / 100 * n)
    lo, hi = wilson_interval(k, n)
    return {
        "success_rate": overall.get("pc_success", float("nan")) / 100,
        "ci95": (lo, hi),
        "n_episodes": n,
        "avg_sum_reward": overall.get("avg_sum_reward", float("nan")),
    }


def plot_curves(path: Path, series: dict[str, tuple[list[float], list[float]]], *, xlabel: str, ylabel: str,
                title: str, logy: bool = False) -> Path:
    """Line plot of named ``(x, y)`` series to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    for name, (x, y) in series.items():
        ax.plot(x, y, label=name, marker="o" if len(x) < 30 else None, ms=3)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if logy:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    if len(series) > 1:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_bars(path: Path, labels: list[str], values: list[float], *, ylabel: str, title: str,
              errors: list[tuple[float, float]] | None = None, logy: bool = False,
              ylim: tuple[float, float] | None = None) -> Path:
    """Bar chart (optionally with asymmetric error bars given as (low, high) absolute values)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    yerr = None
    if errors is not None:
        yerr = [[v - lo for v, (lo, _) in zip(values, errors, strict=True)],
                [hi - v for v, (_, hi) in zip(values, errors, strict=True)]]
    bars = ax.bar(labels, values, yerr=yerr, capsize=4, color="#4C72B0")
    for b, v in zip(bars, values, strict=True):
        ax.annotate(f"{v:.3g}", (b.get_x() + b.get_width() * 0.3, b.get_height()), ha="center", va="bottom",
                    fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if logy:
        ax.set_yscale("log")
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
