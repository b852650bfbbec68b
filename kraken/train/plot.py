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


def plot_runs(runs: dict[str, list], out: str | Path, title: str = "") -> Path:
    """One PNG with three panels: training loss, validation loss and validation minADE by step.

    Args:
      runs: label -> records (read_metrics), one colour each; or label -> a list of records
        lists (the seeds of one ablation variant), drawn as their mean over the steps they share
        with a min-max band.
      out: the .png path (parents created).
      title: the figure title.

    Raises:
      UserError: no run holds a train or val record.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = {name: (value if value and isinstance(value[0], list) else [value]) for name, value in runs.items()}
    if not any(
        r.get("kind") in ("train", "val") for members in groups.values() for records in members for r in records
    ):
        raise UserError(f"runs should hold train or val records, got none in {sorted(runs)}")
    fig, axes = plt.subplots(1, 3, figsize=(17 if len(groups) > 6 else 15, 4.2))
    panels = (
        ("train", "loss", "training loss"),
        ("val", "loss", "validation loss"),
        ("val", "min_ade", "validation minADE (m, 80 steps, best of K)"),
    )
    colours = plt.cm.tab20.colors if len(groups) > 10 else [f"C{i}" for i in range(10)]
    for ax, (kind, field, label) in zip(axes, panels):
        for i, (name, members) in enumerate(groups.items()):
            curves = [
                {r["step"]: r[field] for r in records if r.get("kind") == kind and r.get(field) is not None}
                for records in members
            ]
            curves = [c for c in curves if c]
            if not curves:
                continue
            steps = sorted(set.intersection(*(set(c) for c in curves)))
            if not steps:  # the seeds share no step: draw the first alone
                curves, steps = curves[:1], sorted(curves[0])
            values = np.array([[c[s] for s in steps] for c in curves])
            colour = colours[i % len(colours)]
            ax.plot(steps, values.mean(0), label=name, color=colour, lw=1.2)
            if len(curves) > 1:
                ax.fill_between(steps, values.min(0), values.max(0), color=colour, alpha=0.15, lw=0)
        ax.set_xlabel("step")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
        if field == "loss" and kind == "train":
            ax.set_yscale("symlog", linthresh=10)
    if title:
        fig.suptitle(title, fontsize=11)
    if len(groups) > 6:  # beside the panels, not over the curves
        handles, labels = axes[-1].get_legend_handles_labels()
        fig.legend(handles, labels, loc="center right", fontsize=8)
        fig.tight_layout(rect=(0, 0, 0.85, 1))
    else:
        axes[-1].legend(fontsize=8)
        fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Fixed metadata: the same records give the same bytes.
    fig.savefig(out, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return out
