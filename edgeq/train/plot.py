"""Training curves as a PNG: grasp and push success over iterations (the paper's Figure 7)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..errors import EdgeqError, MissingDependency
from ..fileio import save_figure
from .logger import success_rates


def plot_run(
    run_dir: Union[str, Path],
    output: Union[str, Path],
    window: int = 200,
    title: Optional[str] = None,
    last: Optional[int] = None,
) -> Path:
    """Plot running grasp success, push success and grasp share of a run folder into ``output``
    (up to iteration ``last``, default all)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingDependency("matplotlib", "tools", "training plots") from None
    if window < 1:
        raise EdgeqError(f"window {window} must be >= 1 iteration")
    rates = success_rates(run_dir, window, last)
    it = rates["iteration"]
    if it.size == 0:
        raise EdgeqError(f"'{run_dir}' has no executed actions yet; nothing to plot")
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    ax.plot(it, 100 * rates["grasp"], label="grasp success", color="tab:blue")
    ax.plot(it, 100 * rates["push"], label="push success (scene changed)", color="tab:orange")
    ax.plot(
        it,
        100 * rates["grasp_share"],
        label="grasps / actions",
        color="tab:gray",
        linestyle="--",
        linewidth=1,
    )
    ax.set_xlabel("training iteration")
    ax.set_ylabel(f"% over the previous {window} iterations")
    ax.set_ylim(0, 100)
    ax.set_xlim(0, max(int(it[-1]), 1))
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    last = [
        f"{name} {100 * rates[name][-1]:.0f}%" for name in ("grasp", "push") if np.isfinite(rates[name][-1])
    ]
    ax.set_title(
        title or f"{Path(run_dir).name}: {it[-1]} iterations" + (f" ({', '.join(last)})" if last else ""),
        fontsize=10,
    )
    return save_figure(fig, output)
