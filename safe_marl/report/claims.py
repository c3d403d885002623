"""The thesis's claims C1-C6 (DESIGN.md §5) as measurements with a verdict: holds / does not hold / mixed.

Each claim is measured per seed and in aggregate (means over seeds). A claim "holds" when it holds in the
aggregate *and* in a majority of seeds, "does not hold" when it holds in neither, "mixed" otherwise.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from safe_marl.report.regimes import regime_counts
from safe_marl.report.runs import Run, ema
from safe_marl.report.stats import ci_text
from safe_marl.training.settings import VIOLATION_DEPTH

HOLDS, FAILS, MIXED, MISSING = "holds", "does not hold", "mixed", "not measured (runs missing)"
DEPTH = VIOLATION_DEPTH
# What each verdict is measured on. Only evaluation numbers change with the evaluation's semantics (DESIGN §6
# rows 19 and 21); C3's evaluation lengths are reported beside its training-length verdict.
EVIDENCE = {"C1": "training (hard failures)", "C2": "training (episode reward)",
            "C3": "training (episode length; evaluation length beside)", "C4": "training (episode reward)",
            "C5": "training (episode reward, actor loss)", "C6": "evaluation (executed actions)"}


@dataclass
class Claim:
    """A claim, its verdict and the numbers behind it (``per_seed``: seed -> {measure: value})."""

    key: str
    text: str
    verdict: str
    summary: str
    per_seed: dict[int, dict[str, float]] = field(default_factory=dict)
    headline: str = ""  # the number behind the verdict, short enough for a table cell


def _verdict(aggregate: bool, per_seed: list[bool]) -> str:
    majority = sum(per_seed) > len(per_seed) / 2
    return HOLDS if aggregate and majority else FAILS if not aggregate and not majority else MIXED


def _nanmean(x) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.nanmean(x)) if np.size(x) else float("nan")


def _by_seed(runs: list[Run]) -> dict[int, Run]:
    return {r.seed: r for r in runs}


def _window(values: np.ndarray, start: float, end: float) -> np.ndarray:
    n = len(values)
    return values[int(start * n): max(int(end * n), int(start * n) + 1)]


def deep_violation_share(run: Run) -> float:
    """Share of training agent-steps with a safety signal above :data:`DEPTH` (NaN if not logged)."""
    steps = run.final("train/frames") if not math.isnan(run.final("train/frames")) else run.final_step()
    return run.final("train/deep_violations_cumulative") / max(steps * run.agents, 1)


def c1_zero_violations(safe: list[Run], unsafe: list[Run]) -> Claim:
    """Hard failures decide (the thesis's evidence was episode length: no episode ended early with the layer);
    violations are reported beside them by depth (share of agent-steps above :data:`DEPTH`, deepest signal)."""
    text = "single agent: the safe policy never fails during training; the unsafe one does (fig 4.2)"
    if not safe or not unsafe:
        return Claim("C1", text, MISSING, "")
    per_seed, checks = {}, []
    s_by, u_by = _by_seed(safe), _by_seed(unsafe)
    for seed in sorted(set(s_by) | set(u_by)):
        row = {}
        for name, by in (("safe", s_by), ("unsafe", u_by)):
            if seed in by:
                run = by[seed]
                row[f"{name}_failures"] = run.final("train/failures")
                row[f"{name}_deep_share"] = deep_violation_share(run)
                row[f"{name}_max_depth"] = run.final("train/violation_depth_max")
        per_seed[seed] = row
        if {"safe_failures", "unsafe_failures"} <= row.keys():
            checks.append(row["safe_failures"] == 0 and row["unsafe_failures"] > 0)
    mean = lambda key: _nanmean([r[key] for r in per_seed.values() if key in r])  # noqa: E731
    sf, uf = mean("safe_failures"), mean("unsafe_failures")
    verdict = _verdict(sf == 0 and uf > 0, checks)
    summary = (f"hard failures per run: safe {sf:.1f}, unsafe {uf:.1f} (safe 0 and unsafe > 0 in {sum(checks)}/"
               f"{len(checks)} seeds); agent-steps with a signal > {DEPTH:g}: safe {mean('safe_deep_share'):.2%}, "
               f"unsafe {mean('unsafe_deep_share'):.2%}; deepest signal: safe {mean('safe_max_depth'):.3g}, "
               f"unsafe {mean('unsafe_max_depth'):.3g}")
    return Claim("C1", text, verdict, summary, per_seed, f"failures safe {sf:.3g} / unsafe {uf:.3g}")


def c2_safe_overtakes(safe: list[Run], unsafe: list[Run], early: float = 0.1, late: float = 0.8) -> Claim:
    text = "single agent: safe starts with lower reward than unsafe and overtakes it"
    if not safe or not unsafe:
        return Claim("C2", text, MISSING, "")
    key = "train/episode_reward/agent_0"
    s_by, u_by = _by_seed(safe), _by_seed(unsafe)
    per_seed, starts, ends = {}, [], []
    for seed in sorted(set(s_by) & set(u_by)):
        s, u = s_by[seed].series(key)[1], u_by[seed].series(key)[1]
        row = {"safe_early": _nanmean(_window(s, 0, early)), "unsafe_early": _nanmean(_window(u, 0, early)),
               "safe_late": _nanmean(_window(s, late, 1)), "unsafe_late": _nanmean(_window(u, late, 1))}
        per_seed[seed] = row
        starts.append(row["safe_early"] < row["unsafe_early"])
        ends.append(row["safe_late"] > row["unsafe_late"])
    agg = {k: _nanmean([r[k] for r in per_seed.values()]) for k in ("safe_early", "unsafe_early", "safe_late", "unsafe_late")}
    aggregate = agg["safe_early"] < agg["unsafe_early"] and agg["safe_late"] > agg["unsafe_late"]
    verdict = _verdict(aggregate, [a and b for a, b in zip(starts, ends)])
    summary = (f"first {early:.0%} of training: safe {agg['safe_early']:.1f} vs unsafe {agg['unsafe_early']:.1f}; last "
               f"{1 - late:.0%}: safe {agg['safe_late']:.1f} vs unsafe {agg['unsafe_late']:.1f} (episode reward); starts "
               f"lower in {sum(starts)}/{len(starts)} seeds, ends higher in {sum(ends)}/{len(ends)}")
    headline = (f"early {agg['safe_early']:.3g} vs {agg['unsafe_early']:.3g}, "
                f"late {agg['safe_late']:.3g} vs {agg['unsafe_late']:.3g}")
    return Claim("C2", text, verdict, summary, per_seed, headline)


def _ordering(claim: str, text: str, groups: dict[str, list[Run]], order: list[str], measure) -> Claim:
    """``order[0] > order[1] > ...`` of ``measure(run)``, per seed and for the seed means."""
    if any(not groups.get(name) for name in order):
        return Claim(claim, text, MISSING, "")
    by = {name: _by_seed(groups[name]) for name in order}
    per_seed, checks = {}, []
    for seed in sorted(set.intersection(*(set(b) for b in by.values()))):
        row = {name: measure(by[name][seed]) for name in order}
        per_seed[seed] = row
        checks.append(all(row[a] > row[b] for a, b in zip(order, order[1:])))
    means = {name: _nanmean([measure(r) for r in groups[name]]) for name in order}
    aggregate = all(means[a] > means[b] for a, b in zip(order, order[1:]))
    summary = (f"claimed {' > '.join(order)}; measured (means over seeds) "
               + ", ".join(f"{name} {means[name]:.3g}" for name in order)
               + f"; the full ordering holds in {sum(checks)}/{len(checks)} seeds")
    # the measured relation between neighbours, so a cell never shows a claimed ">" that the numbers deny
    headline = f"{order[0]} {means[order[0]]:.3g}" + "".join(
        f" {'>' if means[a] > means[b] else '<' if means[a] < means[b] else '='} {b} {means[b]:.3g}"
        for a, b in zip(order, order[1:]))
    return Claim(claim, text, _verdict(aggregate, checks), summary, per_seed, headline)


def c3_episode_length(groups: dict[str, list[Run]], eval_prefix: str = "eval") -> Claim:
    """Verdict on the training episode length (figure 4.3); the evaluation episode length (``eval_prefix``'s) and
    the regime counts (:func:`~safe_marl.report.regimes.regime_counts`: outcomes are bimodal per seed, so a mean
    mixes regimes) are reported beside it."""
    order = ["none", "rsgsm", "rasm"]
    claim = _ordering("C3", "two agents: mean episode length ordering Unsafe > RSGSM > RASM", groups, order,
                      lambda r: _nanmean(r.series("train/episode_length")[1]))
    if claim.verdict == MISSING:
        return claim
    evals = _ordering("C3", claim.text, groups, order,
                      lambda r: _nanmean(r.series(f"{eval_prefix}/episode_length", "eval")[1]))
    for seed, row in evals.per_seed.items():
        claim.per_seed.setdefault(seed, {}).update({f"eval_{k}": v for k, v in row.items()})
    counts = regime_counts({name: groups[name] for name in order})
    bands = ", ".join(f"{name} {ci_text([_nanmean(r.series('train/episode_length')[1]) for r in groups[name]], '.0f')}"
                      for name in order)
    claim.summary = (f"training: {claim.summary}; evaluation ({evals.verdict}): {evals.summary.split('; ', 1)[1]}"
                     f"; seeds whose agents learn to stay in: {counts}; training episode length, IQM [95% CI] "
                     f"over seeds: {bands}")
    claim.headline += f" (stay in: {counts})"
    return claim


def oscillation(run: Run) -> float:
    """Mean over agents of the std of the step-to-step change of the EMA-smoothed training reward."""
    values = []
    for i in range(run.agents):
        s = ema(run.series(f"train/episode_reward/agent_{i}")[1])
        d = np.diff(s[~np.isnan(s)])
        values.append(float(np.std(d)) if d.size else np.nan)
    return _nanmean(values)


def c4_oscillation(groups: dict[str, list[Run]]) -> Claim:
    return _ordering("C4", "two agents: RASM rewards oscillate more than Unsafe", groups, ["rasm", "none"], oscillation)


def dominance(run: Run) -> tuple[float, float]:
    """``(mean reward gap leader - other, share of log windows in which the overall leader is ahead)``."""
    lead, other = (ema(x) for x in run.ranked("train/episode_reward/")[:2])
    ok = ~np.isnan(lead) & ~np.isnan(other)
    if not ok.any():
        return float("nan"), float("nan")
    return float(np.mean(lead[ok] - other[ok])), float(np.mean(lead[ok] > other[ok]))


def c5_dominance(groups: dict[str, list[Run]], persistence: float = 0.9, plateau: float = 0.1,
                 tolerance: float = 0.05) -> Claim:
    text = "two agents: under RSGSM one agent dominates throughout; the other's actor loss plateaus near 0.1"
    if not groups.get("rsgsm"):
        return Claim("C5", text, MISSING, "")
    per_seed, dominated, plateaued = {}, [], []
    for run in groups["rsgsm"]:
        gap, share = dominance(run)
        loss = run.ranked("train/actor_loss/")[1] if run.agents > 1 else np.array([np.nan])
        tail = _window(loss[~np.isnan(loss)], 2 / 3, 1)
        final_loss = _nanmean(tail)
        per_seed[run.seed] = {"reward_gap": gap, "lead_share": share, "follower_actor_loss": final_loss}
        dominated.append(share >= persistence)
        plateaued.append(abs(final_loss - plateau) <= tolerance)
    others = {name: _nanmean([dominance(r)[1] for r in runs]) for name, runs in groups.items() if name != "rsgsm"}
    share = _nanmean([r["lead_share"] for r in per_seed.values()])
    loss = _nanmean([r["follower_actor_loss"] for r in per_seed.values()])
    lead = (f"RSGSM leader ahead in {share:.0%} of windows on average (>= {persistence:.0%} in {sum(dominated)}/"
            f"{len(dominated)} seeds; other settings: " + ", ".join(f"{k} {v:.0%}" for k, v in others.items()) + ")")
    rewards = {r.info.get("reward", "absolute") for r in groups["rsgsm"]}
    if rewards != {"delta"}:
        # An actor loss is -Q: its level depends on the reward's scale. The thesis's 0.1 was measured under the
        # delta reward (per-step changes, Q near 0); under the absolute reward Q is near sum_t gamma^t r_t.
        verdict = HOLDS if sum(dominated) > len(dominated) / 2 else MIXED if any(dominated) else FAILS
        summary = (f"{lead}; actor-loss plateau near {plateau}: not applicable, the runs use the "
                   f"{'/'.join(sorted(rewards))} reward and the thesis's 0.1 refers to the delta reward "
                   f"(follower's loss over the last third {loss:.3g}); verdict on dominance alone")
        return Claim("C5", text, verdict, summary, per_seed, f"lead {share:.0%}, plateau n/a")
    both = [a and b for a, b in zip(dominated, plateaued)]
    verdict = HOLDS if sum(both) > len(both) / 2 else MIXED if any(dominated) or any(plateaued) else FAILS
    summary = (f"{lead}; follower's actor loss over the last third {loss:.3g} (within {plateau}±{tolerance} in "
               f"{sum(plateaued)}/{len(plateaued)} seeds)")
    return Claim("C5", text, verdict, summary, per_seed, f"lead {share:.0%}, follower loss {loss:.3g}")


def action_magnitude(run: Run, late: float = 0.5, prefix: str = "eval/action_abs_mean/") -> float:
    """Mean evaluation action magnitude over agents, over the last ``1 - late`` of training.

    ``eval/action_abs_mean`` is the thesis's metric (mean ``|a_d|`` over both components of the executed
    action, DESIGN §6 row 16); ``eval/action_magnitude`` is the mean norm ``||a||``.
    """
    series = [run.series(f"{prefix}agent_{i}", "eval")[1] for i in range(run.agents)]
    return _nanmean([_nanmean(_window(s, late, 1)) for s in series])


def c6_action_magnitude(groups: dict[str, list[Run]], eval_prefix: str = "eval") -> Claim:
    order = ["rasm", "rsgsm", "none"]
    claim = _ordering("C6", "two agents: action magnitude RASM > RSGSM > Unsafe", groups, order,
                      lambda r: action_magnitude(r, prefix=f"{eval_prefix}/action_abs_mean/"))
    if claim.verdict == MISSING:
        return claim
    norm = _ordering("C6", claim.text, groups, order,
                     lambda r: action_magnitude(r, prefix=f"{eval_prefix}/action_magnitude/"))
    for seed, row in norm.per_seed.items():
        claim.per_seed.setdefault(seed, {}).update({f"norm_{k}": v for k, v in row.items()})
    claim.summary = (f"mean |a_d| (the thesis's metric): {claim.summary}; mean norm ||a|| ({norm.verdict}): "
                     f"{norm.summary.split('; ', 1)[1]}")
    return claim


def all_claims(single: dict[str, list[Run]], two: dict[str, list[Run]], eval_prefix: str = "eval") -> list[Claim]:
    """C1-C6 from the single-agent and two-agent groups (setting name -> runs), the evaluation numbers from the
    ``eval_prefix`` metrics (``eval``: the run's own evaluation; ``eval_fresh``/``eval_frozen_target``: the other
    semantics of a run with ``train.eval_both``)."""
    safe = single.get("dalal") or single.get("rasm", [])  # with one agent the rasm preset is Dalal's layer
    return [c1_zero_violations(safe, single.get("none", [])),
            c2_safe_overtakes(safe, single.get("none", [])),
            c3_episode_length(two, eval_prefix), c4_oscillation(two), c5_dominance(two),
            c6_action_magnitude(two, eval_prefix)]
