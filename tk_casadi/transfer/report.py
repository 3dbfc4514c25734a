"""Tables and learning-curve plots of transfer runs (text and PNG only)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tk_casadi.results import write_json_atomic
from tk_casadi.transfer.algorithms import ALGORITHMS
from tk_casadi.transfer.runner import TransferRun

__all__ = ["mean_std", "plot_curves", "rpt_table", "write_json"]


def write_json(path, payload) -> None:
    """Write strict JSON atomically (NaN as null; fsync, then rename): see
    :func:`tk_casadi.results.write_json_atomic`."""
    write_json_atomic(path, payload)


def mean_std(values: Sequence[float | None]) -> str:
    """``"mean ± std"`` of the numbers (std with ddof=0 over seeds), NC counted apart."""
    nums = [float(v) for v in values if v is not None]
    nc = len(values) - len(nums)
    if not nums:
        return "NC" if nc else "-"
    if len(nums) > 1:
        text = f"{np.mean(nums):.1f} ± {np.std(nums):.1f}"
    else:
        text = f"{nums[0]:.0f}" if float(nums[0]).is_integer() else f"{nums[0]:.1f}"
    return text + (f" ({nc} NC)" if nc else "")


def rpt_table(runs: Sequence[TransferRun], paper: dict | None = None) -> str:
    """A Markdown table of R, P and T per algorithm (mean ± std over its seeds).

    Parameters
    ----------
    runs : TransferRun objects, any number of seeds per algorithm
    paper : optional ``{name: (R, P, T)}`` to print beside (T may be "NC")
    """
    by_algo: dict[str, list[TransferRun]] = {}
    for r in runs:
        by_algo.setdefault(r.algorithm, []).append(r)
    order = [a for a in ALGORITHMS if a in by_algo] + [a for a in by_algo if a not in ALGORITHMS]
    head = "| algorithm | seeds | R | P | T |"
    sep = "| --- | --- | --- | --- | --- |"
    if paper is not None:
        head += " paper R | paper P | paper T |"
        sep += " --- | --- | --- |"
    lines = [head, sep]
    for name in order:
        rs = sorted(by_algo[name], key=lambda r: r.seed)
        label = ALGORITHMS[name].label if name in ALGORITHMS else name
        row = (f"| {label} | {len(rs)} | {mean_std([r.rpt.R for r in rs])} | "
               f"{mean_std([r.rpt.P for r in rs])} | {mean_std([r.rpt.T for r in rs])} |")
        if paper is not None:
            pr = paper.get(name)
            row += (" - | - | - |" if pr is None else
                    f" {pr[0]} | {pr[1]} | {pr[2]} |")
        lines.append(row)
    return "\n".join(lines)


def plot_curves(runs: Sequence[TransferRun], path, title: str = "") -> None:
    """Reward per target episode, one line per algorithm (mean over seeds, band = ±std)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_algo: dict[str, list[TransferRun]] = {}
    for r in runs:
        by_algo.setdefault(r.algorithm, []).append(r)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name, rs in by_algo.items():
        n = min(len(r.rewards) for r in rs)
        Y = np.array([r.rewards[:n] for r in rs])
        x = np.arange(1, n + 1)
        label = ALGORITHMS[name].label if name in ALGORITHMS else name
        if len(rs) == 1:
            R, P, T = rs[0].rpt
            label += f" (R {R:.0f}, P {P:.1f}, T {'NC' if T is None else T})"
        ax.plot(x, Y.mean(0), "o-", label=label)
        if len(rs) > 1:
            ax.fill_between(x, Y.mean(0) - Y.std(0), Y.mean(0) + Y.std(0), alpha=0.2)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("target episode (1 = first)")
    ax.set_ylabel("episode reward")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
