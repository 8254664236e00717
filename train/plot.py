"""Loss curves of one or more runs as a PNG (matplotlib):

    python -m train.plot outputs/debug [outputs/other ...] --out loss.png
Panels: loss, L_action (loss_action), L_wm (loss_wm, when logged), learning rate; skipped steps are marked.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated

import tyro

from train.metrics import read_metrics

PANELS = (
    ("loss", "L = L_action + lambda L_wm"),
    ("loss_action", "L_action"),
    ("loss_wm", "L_wm"),
    ("lr", "LR"),
)


def curves(out_dir: str | Path) -> dict[str, tuple[list[int], list[float]]]:
    """{metric: (steps, values)} of a run's metrics.jsonl, the last record per step winning (resumes)."""
    by_step: dict[int, dict] = {}
    for rec in read_metrics(out_dir):
        if "event" not in rec:
            by_step[rec["step"]] = rec
    out: dict[str, tuple[list[int], list[float]]] = {}
    for key, _ in PANELS + (("skipped", ""),):
        steps = [s for s in sorted(by_step) if key in by_step[s]]
        if steps:
            out[key] = (steps, [float(by_step[s][key]) for s in steps])
    return out


def plot_runs(run_dirs: list[str | Path], out_png: str | Path) -> Path:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise RuntimeError(f"train.plot needs matplotlib ({e}); metrics are in <run>/metrics.jsonl") from e
    runs = {str(d): curves(d) for d in run_dirs}
    panels = [(k, title) for k, title in PANELS if any(k in c for c in runs.values())]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.2), squeeze=False)
    for ax, (key, title) in zip(axes[0], panels, strict=True):
        for name, c in runs.items():
            if key in c:
                ax.plot(*c[key], label=Path(name).name)
            if key != "lr" and "skipped" in c and key in c:
                for s in (s for s, v in zip(*c["skipped"], strict=True) if v > 0):
                    ax.axvline(s, color="red", linewidth=0.8, linestyle=":")  # a skipped (non-finite) step
        ax.set_title(title)
        ax.set_xlabel("step")
        if key != "lr":
            ax.set_yscale("log")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


@dataclasses.dataclass
class PlotOptions:
    """Plot loss curves of training runs."""

    runs: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="RUN...")]
    """run output directories (with metrics.jsonl)"""
    out: str = "loss_curves.png"
    """output PNG"""

    def __post_init__(self) -> None:
        if not self.runs:
            raise ValueError("give at least one run directory (RUN...)")


def main(argv: list[str] | None = None) -> int:
    from common.typed_cli import parse

    args = parse(PlotOptions, sys.argv[1:] if argv is None else argv, prog="python -m train.plot")
    print(f"wrote {plot_runs(args.runs, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
