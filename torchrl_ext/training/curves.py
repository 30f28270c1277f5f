"""The learning curve of a run folder's ``metrics.jsonl``: held-out success and return of every evaluated
policy (``<name>_success`` / ``<name>_return`` columns) against the run's counter, the start of an online
phase marked where the rows have one."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["plot_curve"]


def plot_curve(metrics_file: Path, out_png: Path, *, x: str, title: str) -> bool:
    """Write ``out_png`` (two panels: success, return); returns False when no row holds an evaluation."""
    rows = [json.loads(line) for line in Path(metrics_file).read_text().splitlines() if line.strip()]
    evals = {r[x]: r for r in rows if "eval_success" in r}  # the final evaluation may repeat the last step
    if not evals:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    steps = sorted(evals)
    names = sorted({k[: -len("_success")] for r in evals.values() for k in r
                    if k.startswith("eval") and k.endswith("_success")})
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    for name in names:
        pts = [(s, evals[s]) for s in steps if f"{name}_success" in evals[s]]
        ax[0].plot([s for s, _ in pts], [100 * r[f"{name}_success"] for _, r in pts], marker="o", label=name)
        ax[1].plot([s for s, _ in pts], [r[f"{name}_return"] for _, r in pts], marker="o", label=name)
    online = [r[x] for r in rows if r.get("phase") == "online"]
    for a in ax:
        if online:
            a.axvline(min(online), color="grey", ls="--", lw=1, label="online phase starts")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
        a.set_xlabel(x.replace("_", " "))
        a.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v / 1000:g}k" if v else "0"))
    ax[0].set(ylabel="held-out success (%)", ylim=(-2, 102))
    ax[1].set(ylabel="held-out return")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return True
