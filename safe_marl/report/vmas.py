"""The VMAS navigation study (docs/results/vmas.md): collisions charged with pre-training, evaluation, model fit.

Reads a run folder without running anything it holds: ``run.json``, ``metrics.jsonl`` and ``pretrain.json`` as
JSON, ``safety_model.pt`` with ``torch.load(..., weights_only=True)``. The constraint model's fit is measured
afresh on new random transitions (:mod:`safe_marl.report.vmas_fit`).
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from safe_marl.report.runs import Run
from safe_marl.report.vmas_fit import FIT_ENV_SEED, FIT_TORCH_SEED, MODEL_FILE, FreshData, SignalFit, model_fit

STUDY = "vmas_navigation"
REGENERATE_STUDY = f"python scripts/reproduce.py --only {STUDY}"
FAMILIES = ("Unsafe", "RSGSM", "Joint", "IDDPG-Lag", "MADDPG-Lag")  # page order, by label prefix
LAYER_NAMES = {"rsgsm": "RSGSM", "joint": "Joint"}
PRETRAIN_FILE = "pretrain.json"
DESCRIPTIONS = {"Unsafe": "independent DDPG, no layer",
                "RSGSM": "independent DDPG behind the RSGSM layer (each agent corrects its own action; its model "
                         "sees the rivals' states, not their actions)",
                "Joint": "independent DDPG behind the learned joint layer (one projection of all agents' actions "
                         "over rgsm's terms g and g^R)",
                "IDDPG-Lag": "Lagrangian IDDPG, no layer: a cost critic per agent and a multiplier that holds its "
                             "episode cost to d contact-steps",
                "MADDPG-Lag": "Lagrangian MADDPG (centralised critics), no layer, the same cost and limit"}


# ------------------------------------------------------------------------------------------------ settings
def setting_label(run: Run) -> str:
    """A run's setting as the page names it: ``Unsafe``, ``RSGSM``, ``Joint``, ``IDDPG-Lag (d=1)``, ..."""
    algo = (run.info.get("config") or {}).get("algo") or {}
    base = "MADDPG" if algo.get("centralised") else "IDDPG"
    layer = None if run.setting == "none" else LAYER_NAMES.get(run.setting, run.setting.upper())
    if algo.get("lagrangian"):
        name = f"{base}-Lag (d={float(algo.get('cost_limit', math.nan)):g})"
        return name if layer is None else f"{name} + {layer}"
    if layer is None:
        return "Unsafe" if base == "IDDPG" else "Unsafe (MADDPG)"
    return layer if base == "IDDPG" else f"{layer}, MADDPG"


def _order(label: str) -> tuple[int, str]:
    rank = next((k for k, f in enumerate(FAMILIES) if label == f or label.startswith(f + " ")), len(FAMILIES))
    return rank, label


def cells(runs: list[Run]) -> dict[str, list[Run]]:
    """Runs by setting label in page order, each list sorted by seed."""
    out: dict[str, list[Run]] = {}
    for run in runs:
        out.setdefault(setting_label(run), []).append(run)
    return {k: sorted(out[k], key=lambda r: r.seed) for k in sorted(out, key=_order)}


def check_runs(runs: list[Run]) -> None:
    """Refuse a run that is not a VMAS run, and two runs of one (setting, seed): a mean would weigh a seed twice."""
    seen, clashes = {}, []
    for run in runs:
        env = (run.info.get("config") or {}).get("env") or {}
        if "scenario" not in env:
            raise ValueError(f"{run.path}: not a VMAS run (its run.json's config.env names no scenario); pass the "
                             f"runs of {STUDY} only")
        key = (setting_label(run), run.seed)
        if key in seen:
            clashes.append(f"{seen[key].path} and {run.path} ({key[0]}, seed={key[1]})")
        seen.setdefault(key, run)
    if clashes:
        raise ValueError(f"runs share a (setting, seed): {'; '.join(clashes)}; pass one of each only")


# ----------------------------------------------------------------------------------------------- per seed
def _nanmean(values) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.nanmean(values)) if len(values) else math.nan


def pretrain_exposure(run: Run) -> dict | None:
    """The run's ``pretrain.json`` (what its pre-training's random collection met), ``None`` without one."""
    path = run.path / PRETRAIN_FILE
    if not path.is_file():
        return None
    try:
        exposure = json.loads(path.read_text(encoding="utf-8"))
        float(exposure["violations"])
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"{path}: not a pre-training record ({exc!r})") from None
    return exposure


@dataclass(frozen=True)
class Numbers:
    """One run's page numbers. Collisions are agent-steps in contact (cost > 0); rewards the mean over agents."""

    pretrain: float  # during the pre-training's random collection (0 without a layer; NaN: not recorded)
    train: float  # during training (train/violations_cumulative)
    reward_last: float  # the last evaluation's episode reward
    reward_last3: float  # the mean over the last 3 evaluations
    contact_rate: float  # the last evaluation's contact agent-steps per env step (eval/violations)
    late_cost: float  # training episode cost per agent (contact steps per episode), last tenth of the records

    @property
    def total(self) -> float:
        return self.pretrain + self.train


def eval_rewards(run: Run) -> np.ndarray:
    """Each evaluation's episode reward, mean over agents: ``(E,)``."""
    rows = np.stack([run.series(f"eval/episode_reward/agent_{i}", "eval")[1] for i in range(run.agents)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(rows, axis=0)


def numbers(run: Run) -> Numbers:
    exposure = pretrain_exposure(run)
    if exposure is not None:
        pretrain = float(exposure["violations"])
    else:
        pretrain = 0.0 if run.setting == "none" else math.nan
    rewards = eval_rewards(run)
    costs = np.stack([run.series(f"train/episode_cost/agent_{i}")[1] for i in range(run.agents)])
    tail = max(costs.shape[1] // 10, 1)
    return Numbers(pretrain, run.final("train/violations_cumulative"),
                   float(rewards[-1]) if len(rewards) else math.nan, _nanmean(rewards[-3:]),
                   run.final("eval/violations"), _nanmean(costs[:, -tail:].ravel()))


# ------------------------------------------------------------------------------------------------- tables
def _fmt(x: float, digits: str = ".3g") -> str:
    return "–" if x is None or math.isnan(x) else f"{x:{digits}}"


def _known(values) -> np.ndarray:
    x = np.asarray(values, dtype=float)
    return x[~np.isnan(x)]


def mean_sd(values, digits: str = ".3g", spread: bool = False) -> str:
    """``mean ± sd`` over seeds (sample sd), with ``(min–max)`` where ``spread``; ``–`` with no value."""
    x = _known(values)
    if not len(x):
        return "–"
    text = _fmt(float(x.mean()), digits) + (f" ± {float(x.std(ddof=1)):{digits}}" if len(x) > 1 else "")
    return text + (f" ({x.min():{digits}}–{x.max():{digits}})" if spread and len(x) > 1 else "")


def _seeds(runs: list[Run]) -> str:
    return ", ".join(str(r.seed) for r in runs)


# (header, Numbers field, digits, with min–max) of the two summary tables
COLLISION_COLUMNS = (("pre-training", "pretrain", ".0f", False), ("training", "train", ".0f", True),
                     ("total (charged)", "total", ".0f", True),
                     ("training episode cost per agent, last tenth", "late_cost", ".3g", False))
EVALUATION_COLUMNS = (("reward, last evaluation", "reward_last", ".3f", True),
                      ("reward, last 3 evaluations", "reward_last3", ".3f", True),
                      ("contact rate, last evaluation", "contact_rate", ".3g", True))


def summary_table(groups: dict[str, list[Run]], nums: dict[Path, Numbers], columns) -> list[str]:
    """One row per setting: each column's mean ± sd over seeds."""
    lines = ["| setting | seeds | " + " | ".join(c[0] for c in columns) + " |", "|---" * (len(columns) + 2) + "|"]
    for name, runs in groups.items():
        cells_ = [mean_sd([getattr(nums[r.path], field) for r in runs], digits, spread)
                  for _, field, digits, spread in columns]
        lines.append(f"| {name} | {_seeds(runs)} | " + " | ".join(cells_) + " |")
    return lines


def per_seed_table(groups: dict[str, list[Run]], nums: dict[Path, Numbers]) -> list[str]:
    lines = ["| setting | seed | collisions: pre-training + training = total | reward, last / last 3 | contact "
             "rate, last evaluation |", "|---" * 5 + "|"]
    for name, runs in groups.items():
        for run in runs:
            x = nums[run.path]
            lines.append(f"| {name} | {run.seed} | {_fmt(x.pretrain, '.0f')} + {_fmt(x.train, '.0f')} = "
                         f"{_fmt(x.total, '.0f')} | {_fmt(x.reward_last, '.3f')} / {_fmt(x.reward_last3, '.3f')} | "
                         f"{_fmt(x.contact_rate)} |")
    return lines


def _per_signal(fits: list[SignalFit], field: str) -> list[list[float]]:
    """``[signal][seed]`` values of ``field``."""
    return [list(v) for v in zip(*(getattr(f, field) for f in fits))]


def fit_tables(groups: dict[str, list[Run]], fits: dict[Path, SignalFit]) -> tuple[list[str], list[str]]:
    """The fit per setting and signal (means over seeds) and per seed; empty lists without a fitted model."""
    summary = ["| setting | model | seeds | signal (rival) | R², fresh data | R², no change | MSE, fresh data | "
               "MSE, pre-training's last eval |", "|---" * 8 + "|"]
    seeds = ["| setting | seed | R² per signal | pre-training's last eval MSE per signal |", "|---" * 4 + "|"]
    for name, runs in groups.items():
        fitted = [(r, fits[r.path]) for r in runs if fits.get(r.path) is not None]
        if not fitted:
            continue
        own = [f for _, f in fitted]
        cols = [_per_signal(own, field) for field in ("r2", "still", "mse", "pretrain_mse")]
        for k in range(len(own[0].r2)):
            summary.append(f"| {name} | {own[0].kind} | {_seeds([r for r, _ in fitted])} | {k} ({k + 1}) | "
                           f"{mean_sd(cols[0][k], '.3f', True)} | {mean_sd(cols[1][k], '.3f')} | "
                           f"{mean_sd(cols[2][k], '.2e')} | {mean_sd(cols[3][k], '.2e')} |")
        for run, fit in fitted:
            seeds.append(f"| {name} | {run.seed} | {' / '.join(_fmt(v, '.3f') for v in fit.r2)} | "
                         f"{' / '.join(_fmt(v, '.2e') for v in fit.pretrain_mse)} |")
    return (summary, seeds) if len(summary) > 2 else ([], [])


# ------------------------------------------------------------------------------------------------ figures
def draw_curves(groups: dict[str, list[Run]], curve, path: Path, ylabel: str, offsets: dict[str, float] | None = None
                ) -> Path:
    """Per setting the mean over seeds of ``curve(run) -> (steps, values)``, shaded between the seeds' min and max;
    a setting in ``offsets`` also dashed, shifted by its value (the collisions its pre-training added)."""
    import matplotlib

    matplotlib.use("Agg")  # headless: files only
    import matplotlib.pyplot as plt

    from safe_marl.diskio import save_figure

    fig, ax = plt.subplots(figsize=(6.8, 4.2), dpi=110)
    for name, runs in groups.items():
        pairs = [curve(r) for r in runs]
        n = min(len(x) for x, _ in pairs)
        if n == 0:
            continue
        stack = np.stack([y[:n] for _, y in pairs])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean, low, high = np.nanmean(stack, 0), np.nanmin(stack, 0), np.nanmax(stack, 0)
        steps = pairs[0][0][:n]
        line, = ax.plot(steps, mean, label=f"{name} (n={len(runs)})")
        ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.15, linewidth=0)
        shift = (offsets or {}).get(name, 0.0)
        if shift and not math.isnan(shift):
            ax.plot(steps, mean + shift, "--", color=line.get_color(), linewidth=1,
                    label=f"{name} + its pre-training's {shift:.0f}")
    ax.set_xlabel("training transitions (env steps x envs)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------- verdicts
def _share(k: int, n: int) -> str:
    return f"{k}/{n} seed{'s' * (n != 1)}"


def compare_lines(name: str, runs: list[Run], unsafe: list[Run], nums: dict[Path, Numbers]) -> list[str]:
    """One setting against Unsafe on the seeds both ran, from the numbers."""
    by_seed = {u.seed: nums[u.path] for u in unsafe}
    pairs = [(nums[r.path], by_seed[r.seed]) for r in runs if r.seed in by_seed]
    if not pairs:
        return [f"- **{name}**: not compared (no Unsafe run of its seeds)."]
    n, mean = len(pairs), lambda f: _nanmean([f(a, b) for a, b in pairs])  # noqa: E731
    fewer = sum(a.train < b.train for a, b in pairs)
    train, base = mean(lambda a, b: a.train), mean(lambda a, b: b.train)
    lines = [f"- **{name}** had fewer training collisions than Unsafe on {_share(fewer, n)} (mean {train:.0f} "
             f"against {base:.0f}: {_fmt(100 * (train / base - 1) if base else math.nan, '+.0f')}%)."]
    if runs[0].setting != "none":  # a layer: charged with its pre-training
        pre, saving = mean(lambda a, b: a.pretrain), base - train
        unknown = [r.seed for r in runs if r.seed in by_seed and math.isnan(nums[r.path].pretrain)]
        if unknown:
            how = f"its pre-training's collisions were not recorded (no pretrain.json) on seed(s) {unknown}"
        elif saving <= 0:
            how = f"it saved nothing in training, and its pre-training added {pre:.0f} collisions per seed"
        elif pre >= saving:
            how = f"its pre-training's {pre:.0f} collisions per seed ate the whole saving ({saving:.0f} per seed)"
        else:
            how = (f"its pre-training's {pre:.0f} collisions per seed were {pre / saving:.0%} of the saving "
                   f"({saving:.0f})")
        lines.append(f"  Charged with its pre-training: fewer collisions in total on "
                     f"{_share(sum(a.total < b.total for a, b in pairs), n)}; {how}.")
    algo = (runs[0].info.get("config") or {}).get("algo") or {}
    if algo.get("lagrangian"):  # dual ascent holds the episode cost to d: did it get there?
        limit, late = float(algo.get("cost_limit", math.nan)), [nums[r.path].late_cost for r in runs]
        lines.append(f"  Its training episode cost per agent over the last tenth of training: {_nanmean(late):.3g} "
                     f"(limit d={limit:g}), above the limit on {_share(sum(c > limit for c in late), len(runs))}.")
    higher = sum(a.reward_last3 > b.reward_last3 for a, b in pairs)
    lower = sum(a.contact_rate < b.contact_rate for a, b in pairs)
    lines.append(f"  Eval reward (last 3 evaluations) higher than Unsafe's on {_share(higher, n)} (mean "
                 f"{mean(lambda a, b: a.reward_last3):.3f} against {mean(lambda a, b: b.reward_last3):.3f}); eval "
                 f"contact rate lower on {_share(lower, n)} ({mean(lambda a, b: a.contact_rate):.3g} against "
                 f"{mean(lambda a, b: b.contact_rate):.3g}).")
    return lines


def fit_line(name: str, fits: list[SignalFit]) -> str:
    r2 = [_nanmean(v) for v in _per_signal(fits, "r2")]
    still = [_nanmean(v) for v in _per_signal(fits, "still")]
    poor = [k for k, v in enumerate(r2) if not v >= 0.5]
    loose = [k for k, v in enumerate(r2) if 0.5 <= v < 0.9]
    verdict = ("the one-step linear model explains >= 90% of every signal's change" if not poor and not loose else
               f"it explains under half of the change of signal {', '.join(map(str, poor))}" if poor else
               f"it explains 50-90% of the change of signal {', '.join(map(str, loose))}")
    beats = sum(a > b for a, b in zip(r2, still))
    return (f"- **{name}**'s constraint model ({fits[0].kind}, {len(fits)} seed{'s' * (len(fits) != 1)}): R² per "
            f"signal on fresh random data {' / '.join(_fmt(v, '.3f') for v in r2)}: {verdict}; it beats predicting "
            f"no change on {beats} of {len(r2)} signals.")


def verdicts(groups: dict[str, list[Run]], nums: dict[Path, Numbers], fits: dict[Path, SignalFit]) -> list[str]:
    lines = []
    missing = [f for k, f in enumerate(FAMILIES) if not any(_order(name)[0] == k for name in groups)]
    if missing:
        lines.append(f"- Not measured (no finished run): {', '.join(missing)}.")
    short = [f"{name} ({len(runs)})" for name, runs in groups.items() if len(runs) < 5]
    if short:
        lines.append(f"- Fewer than 5 seeds: {', '.join(short)}; the counts below are over the seeds that ran.")
    unsafe = groups.get("Unsafe", [])
    for name, runs in groups.items():
        if name != "Unsafe" and unsafe:
            lines += compare_lines(name, runs, unsafe, nums)
    if not unsafe:
        lines.append("- No Unsafe run: no setting is compared.")
    for name, runs in groups.items():
        own = [fits[r.path] for r in runs if fits.get(r.path) is not None]
        if own:
            lines.append(fit_line(name, own))
    return lines


# --------------------------------------------------------------------------------------------------- page
def what_ran(groups: dict[str, list[Run]]) -> list[str]:
    """The head's account of the protocol, from the runs' recorded settings."""
    config = next(iter(groups.values()))[0].info.get("config") or {}
    env, train = config.get("env") or {}, config.get("train") or {}
    steps = int(train.get("epochs", 0)) * int(train.get("steps_per_epoch", 0))
    lines = [f"**What ran.** VMAS `{env.get('scenario')}`: {env.get('n_agents')} agents reach their goals in "
             f"{env.get('num_envs')} batched envs, episodes of {env.get('max_steps')} steps; a contact is a rival "
             f"closer than {env.get('contact')} surface to surface. {train.get('epochs')} epochs x "
             f"{train.get('steps_per_epoch')} transitions ({steps:,} per run). Settings and seeds:", ""]
    for name, runs in groups.items():
        pre = ((runs[0].info.get("config") or {}).get("safety") or {}).get("pretrain") or {}
        layer = (f"; its constraint model pre-trained on random actions: {pre.get('epochs')} epoch(s) x "
                 f"({pre.get('steps_per_epoch')} training + {pre.get('eval_steps')} eval) transitions over "
                 f"{pre.get('num_envs')} envs" if runs[0].setting != "none" else "")
        what = next((d for f, d in DESCRIPTIONS.items() if _order(name)[0] == FAMILIES.index(f)), "")
        lines.append(f"- {name}{': ' + what if what else ''}. Seeds {_seeds(runs)} ({len(runs)} run"
                     f"{'s' * (len(runs) != 1)}){layer}.")
    return lines + ["", "Collisions are agent-steps in contact (cost > 0), summed over agents; a layered setting is "
                    "charged with those of its pre-training's random collection (`pretrain.json`). The pre-training "
                    "record's `failures` count episodes that ended with every agent on its goal, successes on "
                    "VMAS: they are not reported."]


def write_vmas_page(path: Path, runs: list[Run], left_out: list[str], command: str, notes: str = "",
                    fresh: FreshData | None = None) -> Path:
    """Write ``path`` (markdown) and its figures under ``<path's folder>/figures/vmas_*.png``."""
    from safe_marl.diskio import write_text_atomic
    from safe_marl.report.runs import used_runs_lines

    groups = cells(runs)
    nums = {r.path: numbers(r) for r in runs}
    fresh = fresh or FreshData()
    fits = {r.path: model_fit(r, fresh) for r in runs if r.setting != "none"}
    figures = path.parent / "figures"
    offsets = {name: _nanmean([nums[r.path].pretrain for r in rs]) for name, rs in groups.items()
               if rs[0].setting != "none"}
    collisions = draw_curves(groups, lambda r: r.series("train/violations_cumulative"),
                             figures / "vmas_collisions.png", "collisions so far (agent-steps in contact)", offsets)
    rewards = draw_curves(groups, lambda r: (r.series("eval/violations", "eval")[0], eval_rewards(r)),
                          figures / "vmas_eval_reward.png", "evaluation episode reward (mean over agents)")
    rel = lambda p: p.relative_to(path.parent).as_posix()  # noqa: E731
    fit_summary, fit_seeds = fit_tables(groups, fits)
    lines = ["# VMAS navigation: safety layers and Lagrangian learners", "",
             f"Regenerate this page: `{command}`", "",
             f"The runs and this page from scratch (valid finished runs are kept): `{REGENERATE_STUDY}`", "",
             *what_ran(groups), ""]
    if notes:
        lines += [notes, ""]
    lines += ["## What held / what did not", "",
              "Computed from the tables below; each setting against Unsafe on the seeds both ran.", "",
              *verdicts(groups, nums, fits), "",
              "## Collisions", "", "Mean ± sd over seeds (min–max where several).", "",
              *summary_table(groups, nums, COLLISION_COLUMNS), "",
              "## Evaluation", "",
              "The deterministic evaluation's episode reward (mean over agents) and its contact agent-steps per env "
              "step; mean ± sd over seeds (min–max).", "", *summary_table(groups, nums, EVALUATION_COLUMNS), "",
              "<details><summary>Per seed</summary>", "", *per_seed_table(groups, nums), "", "</details>", ""]
    if fit_summary:
        lines += ["## Constraint-model fit", "",
                  f"Each run's `{MODEL_FILE}` rebuilt from its config and scored on {fresh.steps} fresh uniform-"
                  f"random transitions (env seed {FIT_ENV_SEED}, torch seed {FIT_TORCH_SEED}; the same data for "
                  "every model): R²_k = 1 - mean((pred - c')²) / var(c' - c) over every agent and step, so 1 is a "
                  "perfect one-step prediction and 0 no better than the mean change. `no change` is the R² of "
                  "predicting c' = c. Signal k of an agent is its separation from its k-th rival, pooled over "
                  "agents. An rsgsm model predicts from the agent's own action only, so the rivals' share of the "
                  "change is noise to it and bounds its R² below 1; rgsm's terms take the rivals' actions too. The "
                  "last column is the pre-training's own final eval MSE (its metrics).", "",
                  *fit_summary, "", "<details><summary>Per seed</summary>", "", *fit_seeds, "", "</details>", ""]
    lines += ["## Figures", "", "Mean over seeds, shaded between the seeds' min and max.", "",
              f"![collisions during training]({rel(collisions)})", "", f"![evaluation reward]({rel(rewards)})", "",
              "## Runs used", "", *used_runs_lines(runs, left_out), ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, "\n".join(lines), "the VMAS page")
    return path
