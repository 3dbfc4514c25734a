"""Tables and learning-curve plots of transfer runs (text and PNG only)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tk_casadi.results import write_json_atomic
from tk_casadi.transfer.algorithms import ALGORITHMS
from tk_casadi.transfer.metrics import wilson_interval
from tk_casadi.transfer.runner import TransferRun

__all__ = ["MARK", "MEASURES_NOTE", "l_value", "learned_text", "mean_std", "plot_curves",
           "rpt_table", "t_text", "write_json"]

#: mark of a converged T whose P is below the task's success level
MARK = "†"

#: what the tables' columns mean, printed under them
MEASURES_NOTE = (
    "R: summed reward over the target episodes; P: mean of the last three; T: first "
    "episode reaching 95 % of P (NC: not converged: the last three not within 10 % of P, "
    "or P at or below 5 % of the maximum episode reward); " + MARK + ": T of a curve that "
    "settled at a failure: not all of its last three episodes met the task's success "
    "criterion (where that was not recorded: its P is below the success level, the least "
    "reward of an episode that meets the criterion, which implies it); L: "
    "the first target episode from which every later one met the success criterion "
    "(never: the last one did not; ?: not recorded); learned: seeds with an L, of those "
    "with a known L, and the 95 % Wilson interval of that fraction.")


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


def t_text(runs: Sequence[TransferRun]) -> str:
    """T of the runs as :func:`mean_std` gives it, with the count of converged seeds that
    settled at a failure (``MARK``, :attr:`TransferRun.settled_at_failure`; a single run:
    ``"3 †"``)."""
    text = mean_std([r.rpt.T for r in runs])
    marked = sum(r.settled_at_failure for r in runs)
    if not marked:
        return text
    if len(runs) == 1:
        return f"{text} {MARK}"
    if text.endswith(" NC)"):
        return text[:-1] + f", {marked} {MARK})"
    return text + f" ({marked} {MARK})"


def l_value(run: TransferRun) -> str:
    """One run's L: the episode, ``"never"`` or ``"?"`` (not recorded)."""
    if not run.L_known:
        return "?"
    return "never" if run.L is None else str(run.L)


def learned_text(runs: Sequence[TransferRun]) -> str:
    """``"k of n (low-high)"``: seeds that learned, of those with a known L, with the 95 %
    Wilson interval; ``"?"`` when no run recorded it, ``(u ?)`` for the unknown ones."""
    known = [r for r in runs if r.L_known]
    if not known:
        return "?"
    k, n = sum(r.L is not None for r in known), len(known)
    lo, hi = wilson_interval(k, n)
    unknown = len(runs) - n
    return f"{k} of {n} ({lo:.2f}-{hi:.2f})" + (f" ({unknown} ?)" if unknown else "")


def rpt_table(runs: Sequence[TransferRun], paper: dict | None = None) -> str:
    """A Markdown table of R, P, T (mean ± std over its seeds), L and the seeds that
    learned per algorithm (:data:`MEASURES_NOTE` says what each column means).

    Parameters
    ----------
    runs : TransferRun objects, any number of seeds per algorithm
    paper : optional ``{name: (R, P, T)}`` to print beside (T may be "NC")
    """
    by_algo: dict[str, list[TransferRun]] = {}
    for r in runs:
        by_algo.setdefault(r.algorithm, []).append(r)
    order = [a for a in ALGORITHMS if a in by_algo] + [a for a in by_algo if a not in ALGORITHMS]
    head = "| algorithm | seeds | R | P | T | L | learned |"
    sep = "| --- | --- | --- | --- | --- | --- | --- |"
    if paper is not None:
        head += " paper R | paper P | paper T |"
        sep += " --- | --- | --- |"
    lines = [head, sep]
    for name in order:
        rs = sorted(by_algo[name], key=lambda r: r.seed)
        label = ALGORITHMS[name].label if name in ALGORITHMS else name
        row = (f"| {label} | {len(rs)} | {mean_std([r.rpt.R for r in rs])} | "
               f"{mean_std([r.rpt.P for r in rs])} | {t_text(rs)} | "
               f"{', '.join(l_value(r) for r in rs)} | {learned_text(rs)} |")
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
            R, P, _ = rs[0].rpt
            label += f" (R {R:.0f}, P {P:.1f}, T {t_text(rs)}, L {l_value(rs[0])})"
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
