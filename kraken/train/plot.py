"""PNG plots of training runs: the loss curves and validation metrics from metrics.jsonl (matplotlib, Agg)."""

from __future__ import annotations

import json
from pathlib import Path

from kraken.errors import UserError

__all__ = ["read_metrics", "plot_runs"]


def read_metrics(run: str | Path) -> list[dict]:
    """The records of a run folder's metrics.jsonl (or of that file itself); lines cut short are skipped.

    Raises:
      FileNotFoundError: no metrics.jsonl there.
    """
    path = Path(run)
    if path.is_dir():
        path = path / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"run should be a training folder holding metrics.jsonl, got {str(run)!r}")
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def plot_runs(runs: dict[str, list[dict]], out: str | Path, title: str = "") -> Path:
    """One PNG with three panels: training loss, validation loss and validation minADE by step.

    Args:
      runs: label -> records (read_metrics); several runs share the axes (one colour each).
      out: the .png path (parents created).
      title: the figure title.

    Raises:
      ValueError: no run holds a train or val record.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not any(r.get("kind") in ("train", "val") for records in runs.values() for r in records):
        raise UserError(f"runs should hold train or val records, got none in {sorted(runs)}")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    panels = (("train", "loss", "training loss"), ("val", "loss", "validation loss"),
              ("val", "min_ade", "validation minADE (m, 80 steps, best of K)"))
    for ax, (kind, field, label) in zip(axes, panels):
        for i, (name, records) in enumerate(runs.items()):
            pts = [(r["step"], r[field]) for r in records if r.get("kind") == kind and r.get(field) is not None]
            if pts:
                ax.plot(*zip(*pts), label=name, color=f"C{i % 10}", lw=1.2)
        ax.set_xlabel("step")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
        if field == "loss" and kind == "train":
            ax.set_yscale("symlog", linthresh=10)
    axes[-1].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Fixed metadata: the same records give the same bytes.
    fig.savefig(out, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return out
