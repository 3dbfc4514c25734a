"""The paper's three studies as configurations: ``cartpole``, ``mountain_car``, ``helicopter``,
and one beyond the paper, ``multi_source`` (several sources at once).

Each is a function ``(quick=False) -> StudyConfig``; ``quick=True`` is the CI size (one
seed, two learned episodes, ten-step episodes and horizon, a handful of source rows, three
IPOPT iterations: a smoke test of the whole pipeline, no claim). The paper's numbers
(Munoz de Cote, Garcia & Morales 2016, Tables 1-3) are copied into ``paper`` as printed.
Settings the paper does not give are chosen here and listed in ``notes`` (the report
prints them).
"""

from __future__ import annotations

import dataclasses

from tk_casadi.errors import OptionError
from tk_casadi.study.config import (
    Budgets,
    LearnedSource,
    Row,
    StoredSource,
    StudyConfig,
    Target,
)

__all__ = ["STUDIES", "cartpole", "get_study", "helicopter", "mountain_car", "multi_source"]


def _rows(*triples):
    names = ("pilco", "qtl", "transfer_all", "simple_filter", "lazaric_filter", "tk_all",
             "tk_simple", "tk_laza")
    return dict(zip(names, [list(t) for t in triples], strict=True))


#: Table 1 (inverted pendulum / cart-pole; pole mass x 0.5 kg): R, P, T as printed
PAPER_TABLE_1 = {
    "x0.5": _rows(("216.00", "33.1", "8"), ("267.56", "33.62", "8"), ("42.10", "5.3", "NC"),
                  ("296.41", "33.23", "7"), ("336.70", "33.00", "6"), ("200.58", "32.01", "10"),
                  ("344.99", "33.15", "6"), ("346.35", "33.06", "5")),
    "x2": _rows(("206.10", "35.54", "10"), ("236.43", "35.66", "8"), ("48.16", "4.61", "NC"),
                ("342.51", "34.06", "8"), ("359.73", "33.61", "7"), ("217.43", "34.61", "10"),
                ("380.94", "33.45", "5"), ("383.37", "34.00", "6")),
    "x3": _rows(("218.63", "33.33", "22"), ("602.55", "32.68", "10"),
                ("100.25", "5.87", "NC"), ("541.38", "31.95", "15"), ("560.69", "32.07", "15"),
                ("256.90", "31.58", "14"), ("641.18", "31.79", "21"),
                ("613.58", "31.19", "13")),
    "x4": _rows(("204.42", "29.72", "25"), ("539.79", "29.97", "12"), ("88.46", "3.75", "NC"),
                ("564.21", "28.66", "15"), ("605.71", "29.36", "13"), ("237.00", "29.81", "25"),
                ("613.44", "28.85", "14"), ("616.58", "29.19", "14")),
}

#: Table 2 (mountain car; engine power x the source's): R, P, T as printed
PAPER_TABLE_2 = {
    "x0.5": _rows(("26.39", "3.01", "4"), ("51.21", "5.55", "6"), ("17.56", "2.54", "NC"),
                  ("45.81", "4.32", "6"), ("46.78", "5.23", "6"), ("50.57", "5.31", "6"),
                  ("51.34", "5.30", "4"), ("54.70", "5.84", "4")),
    "x1.5": _rows(("173.72", "21.94", "7"), ("222.60", "23.64", "2"), ("52.90", "5.22", "NC"),
                  ("186.32", "25.32", "6"), ("191.28", "20.47", "4"), ("232.47", "24.74", "5"),
                  ("249.75", "25.13", "4"), ("289.75", "24.23", "3")),
    "x3": _rows(("265.48", "32.60", "7"), ("206.60", "25.31", "5"), ("64.05", "6.87", "NC"),
                ("202.70", "30.23", "7"), ("223.68", "27.64", "9"), ("252.73", "30.41", "6"),
                ("268.78", "32.19", "6"), ("279.78", "32.34", "5")),
}

#: Table 3 (quadcopter -> helicopter): total reward, final performance, convergence time
PAPER_TABLE_3 = {
    "helicopter": {**_rows(("1809.44", "132.50", "24"), ("2225.46", "131.99", "22"),
                           ("467.89", "22.5", "NC"), ("2388.77", "128.69", "22"),
                           ("2578.79", "129.77", "20"), ("2811.15", "131.33", "18"),
                           ("3169.64", "131.39", "17"), ("3212.75", "130.29", "15")),
                   "reference": ["-", "126.79", "-"]},
}

_QUICK_NOTE = ("quick size (CI smoke test): one seed, one or two learned episodes of 10 "
               "steps, horizon 10, few source rows, 3 IPOPT iterations; the numbers mean "
               "nothing")


def _quick(cfg: StudyConfig, m: int | None, episodes: int = 2,
           gp_max_iter: int | None = None) -> StudyConfig:
    return dataclasses.replace(cfg, name=cfg.name + "_quick", seeds=(0,), episodes=episodes,
                               m=m, budgets=Budgets(max_iter=3, horizon=10, episode_steps=10,
                                                    gp_max_iter=gp_max_iter),
                               notes=(_QUICK_NOTE,))


def cartpole(quick: bool = False) -> StudyConfig:
    """Table 1: the cart-pole, pole 0.5 kg -> 0.25, 1.0, 1.5, 2.0 kg."""
    cfg = StudyConfig(
        name="cartpole", plant="cartpole", source=StoredSource(shipped="cartpole_source"),
        targets=tuple(Target(f"x{f:g}", "cartpole", {"pole_mass": 0.5 * f}, f"{f:g}x")
                      for f in (0.5, 2.0, 3.0, 4.0)),
        episodes=8, paper=PAPER_TABLE_1, paper_table="Table 1",
        notes=("source: the shipped cart-pole artefact (dm-control cart-pole, pole 0.5 kg, "
               "PILCO from scratch, 1 random + 5 controlled 4 s episodes, seed 4): m = 240 "
               "rows where the paper had about 285; n = 40 steps of 0.1 s per episode (the "
               "paper: 17)",
               "9 target episodes per run (the paper does not say how many; its T reaches "
               "25, so its PILCO rows ran longer); the source run's budgets: 50 RBFs, "
               "horizon 40, 100 IPOPT iterations per search",
               "initial states drawn from the plant's initial distribution with each seed "
               "(the paper: 'randomly selected')"))
    return _quick(cfg, m=60, gp_max_iter=30) if quick else cfg


def mountain_car(quick: bool = False) -> StudyConfig:
    """Table 2: the mountain car, engine power x0.5, x1.5, x3 of the source's."""
    source = LearnedSource(seed=0, random_episodes=1, episodes=9, n_basis=30, max_iter=100)
    cfg = StudyConfig(
        name="mountain_car", plant="mountain_car", source=source,
        targets=tuple(Target(f"x{f:g}", "mountain_car", {"engine_power": f}, f"{f:g}x")
                      for f in (0.5, 1.5, 3.0)),
        episodes=8, paper=PAPER_TABLE_2, paper_table="Table 2",
        notes=("source learned first: PILCO from scratch on engine power 1, 1 random + 9 "
               "controlled episodes of 40 steps, so m = 400 and n = 40 as in the paper",
               "30 RBFs, horizon = the 40-step episode, 100 IPOPT iterations per search "
               "(the paper gives no policy size or budget); 9 target episodes per run",
               "Table 2's middle column is 1.5x (its caption says 2x); the targets follow "
               "the column headings and the text"))
    if quick:
        cfg = dataclasses.replace(cfg, source=LearnedSource(
            seed=0, random_episodes=1, episodes=1, n_basis=5, max_iter=3, horizon=10,
            episode_steps=10, gp_max_iter=30))
        return _quick(cfg, m=None, gp_max_iter=30)
    return cfg


def helicopter(quick: bool = False) -> StudyConfig:
    """Table 3: quadcopter -> helicopter, with the LQR autopilot as the reference row."""
    source = LearnedSource(seed=0, random_episodes=1, episodes=29, n_basis=10, max_iter=60,
                           policy="linear", init="autopilot")
    cfg = StudyConfig(
        name="helicopter", plant="quadcopter", source=source,
        targets=(Target("helicopter", "helicopter", {}, "helicopter"),),
        episodes=24, reference="autopilot", paper=PAPER_TABLE_3, paper_table="Table 3",
        notes=("source learned first: PILCO on the quadcopter from a linear clone of the "
               "LQR autopilot (Learner.imitate: noisy autopilot flights, one DAgger round; "
               "the paper's jump start, section 4; from random actions PILCO never reaches "
               "the 0.25 m reward), 1 clone + 29 controlled episodes of 50 steps, so "
               "m = 1500 and n = 50 as in the paper",
               "linear policy (PILCO's conlin; 10 RBFs cloned the autopilot unreliably), "
               "horizon = the 50-step episode, 60 IPOPT iterations per search (the paper "
               "gives neither); 25 target episodes per run (its T reaches 24)",
               "reference row: our LQR autopilot (models.autopilot) in place of V-REP's, "
               "one episode per seed",
               "training sets above 300 rows need the sparse (FITC) GP; without it every "
               "fit is a full GP on up to m rows"))
    if quick:
        cfg = dataclasses.replace(cfg, source=LearnedSource(
            seed=0, random_episodes=1, episodes=1, n_basis=3, max_iter=3, horizon=10,
            episode_steps=10, gp_max_iter=20, policy="linear", init="autopilot"))
        # 12 GPs on 19 inputs: one learned episode and short GP fits keep it under a minute
        return _quick(cfg, m=None, episodes=1, gp_max_iter=20)
    return cfg


#: the cart-pole source artefacts of the multi-source study: pole mass -> shipped name
MULTI_SOURCES = {"0.25": "cartpole_source_pole0.25", "0.5": "cartpole_source",
                 "1.0": "cartpole_source_pole1.0"}


def multi_source(quick: bool = False) -> StudyConfig:
    """Beyond the paper: cart-pole sources at pole 0.25, 0.5 and 1.0 kg, targets 1.5 and
    2.0 kg; PILCO, the best single-source row from each source, the multi-source rows
    (one per selection rule) and the default rule without its farthest source."""
    sources = {f"pole{k}": StoredSource(shipped=v) for k, v in MULTI_SOURCES.items()}
    order = ("pole1.0", "pole0.5", "pole0.25")   # nearest first: its policy runs first
    rows = [Row("pilco", "pilco", label="PILCO")]
    rows += [Row(f"tk_laza_residual_{k}kg", "tk_laza_residual", (f"pole{k}",),
                 f"TK_laza (residual) from {k} kg") for k in ("0.25", "0.5", "1.0")]
    rows += [Row(name, name, order, f"TK multi ({rule}), 3 sources")
             for name, rule in (("tk_multi_best_fit", "best fit"),
                                ("tk_multi_proportional", "proportional"),
                                ("tk_multi_certainty", "certainty"),
                                ("tk_multi_optimistic", "optimistic"))]
    rows.append(Row("tk_multi_best_fit_without_0.25kg", "tk_multi_best_fit", order[:2],
                    "TK multi (best fit), without the 0.25 kg source"))
    cfg = StudyConfig(
        name="multi_source", plant="cartpole", source=sources["pole0.5"],
        targets=tuple(Target(f"pole{mass:g}", "cartpole", {"pole_mass": mass},
                             f"{mass:g} kg") for mass in (1.5, 2.0)),
        sources=sources, rows=tuple(rows), episodes=8,
        notes=("sources: three cart-pole artefacts shipped in the package, pole 0.25, 0.5 "
               "and 1.0 kg, each made by `tk-casadi source --param pole_mass=M --seed 4 "
               "--episodes 5` (PILCO from scratch, 1 random + 5 controlled 4 s episodes, "
               "m = 240 rows each); the targets start from the 0.5 kg source's parameters "
               "and settings (50 RBFs, horizon 40, 100 IPOPT iterations per search)",
               "single-source rows: TK_laza (residual), the best single-source row of the "
               "x2 comparison in docs/transfer.md; the multi-source rows use the same "
               "filter and reading, m = 240 rows in all (prototypes drawn from all sources "
               "together), and run the 1.0 kg source's policy in their first episode (the "
               "first source listed)",
               "the last row leaves out the 0.25 kg source, the farthest from both "
               "targets: whether adding a poor source makes the default rule worse"))
    return _quick(cfg, m=60, gp_max_iter=30) if quick else cfg


#: the named studies of ``tk-casadi study NAME``
STUDIES = {"cartpole": cartpole, "mountain_car": mountain_car, "helicopter": helicopter,
           "multi_source": multi_source}


def get_study(name: str, quick: bool = False) -> StudyConfig:
    """The configuration of a named study (OptionError listing the names otherwise)."""
    try:
        make = STUDIES[name]
    except KeyError:
        raise OptionError(f"no study named {name!r}; studies: {list(STUDIES)}") from None
    return make(quick=quick)
