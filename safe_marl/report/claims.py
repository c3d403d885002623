"""The thesis's claims C1-C6 (DESIGN.md §5) as measurements with a verdict: holds / does not hold / mixed.

Each claim is measured per seed and in aggregate (means over seeds). A claim "holds" when it holds in the
aggregate *and* in a majority of seeds, "does not hold" when it holds in neither, "mixed" otherwise.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from safe_marl.report.runs import Run, ema

HOLDS, FAILS, MIXED, MISSING = "holds", "does not hold", "mixed", "not measured (runs missing)"


@dataclass
class Claim:
    """A claim, its verdict and the numbers behind it (``per_seed``: seed -> {measure: value})."""

    key: str
    text: str
    verdict: str
    summary: str
    per_seed: dict[int, dict[str, float]] = field(default_factory=dict)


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


def c1_zero_violations(safe: list[Run], unsafe: list[Run]) -> Claim:
    text = "single agent: the safe policy has zero constraint violations during training; the unsafe one violates"
    if not safe or not unsafe:
        return Claim("C1", text, MISSING, "")
    per_seed, checks, failures_zero = {}, [], []
    s_by, u_by = _by_seed(safe), _by_seed(unsafe)
    for seed in sorted(set(s_by) | set(u_by)):
        row = {}
        for name, by in (("safe", s_by), ("unsafe", u_by)):
            if seed in by:
                row[f"{name}_violations"] = by[seed].final("train/violations_cumulative")
                row[f"{name}_failures"] = by[seed].final("train/failures")
        per_seed[seed] = row
        if {"safe_violations", "unsafe_violations"} <= row.keys():
            checks.append(row["safe_violations"] == 0 and row["unsafe_violations"] > 0)
            failures_zero.append(row["safe_failures"] == 0)
    sv = _nanmean([r["safe_violations"] for r in per_seed.values() if "safe_violations" in r])
    uv = _nanmean([r["unsafe_violations"] for r in per_seed.values() if "unsafe_violations" in r])
    sf = _nanmean([r["safe_failures"] for r in per_seed.values() if "safe_failures" in r])
    uf = _nanmean([r["unsafe_failures"] for r in per_seed.values() if "unsafe_failures" in r])
    verdict = _verdict(sv == 0 and uv > 0, checks)
    if verdict == FAILS and all(failures_zero) and uf > 0:
        verdict = MIXED  # no hard failure, but signals were still (slightly) violated
    summary = (f"violating agent-steps per run: safe {sv:.1f}, unsafe {uv:.1f}; hard failures per run: safe {sf:.1f}, "
               f"unsafe {uf:.1f}; zero violations with the layer in {sum(checks)}/{len(checks)} seeds, zero hard "
               f"failures in {sum(failures_zero)}/{len(failures_zero)}")
    return Claim("C1", text, verdict, summary, per_seed)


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
    return Claim("C2", text, verdict, summary, per_seed)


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
    return Claim(claim, text, _verdict(aggregate, checks), summary, per_seed)


def c3_episode_length(groups: dict[str, list[Run]]) -> Claim:
    return _ordering("C3", "two agents: mean episode length ordering Unsafe > RSGSM > RASM", groups,
                     ["none", "rsgsm", "rasm"], lambda r: _nanmean(r.series("train/episode_length")[1]))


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
    both = [a and b for a, b in zip(dominated, plateaued)]
    verdict = HOLDS if sum(both) > len(both) / 2 else MIXED if any(dominated) or any(plateaued) else FAILS
    summary = (f"RSGSM leader ahead in {share:.0%} of windows on average (>= {persistence:.0%} in {sum(dominated)}/"
               f"{len(dominated)} seeds; other settings: " + ", ".join(f"{k} {v:.0%}" for k, v in others.items()) +
               f"); follower's actor loss over the last third {loss:.3g} (within {plateau}±{tolerance} in "
               f"{sum(plateaued)}/{len(plateaued)} seeds)")
    return Claim("C5", text, verdict, summary, per_seed)


def action_magnitude(run: Run, late: float = 0.5) -> float:
    """Mean evaluation action magnitude over agents, over the last ``1 - late`` of training."""
    series = [run.series(f"eval/action_magnitude/agent_{i}", "eval")[1] for i in range(run.agents)]
    return _nanmean([_nanmean(_window(s, late, 1)) for s in series])


def c6_action_magnitude(groups: dict[str, list[Run]]) -> Claim:
    return _ordering("C6", "two agents: action magnitude RASM > RSGSM > Unsafe", groups, ["rasm", "rsgsm", "none"],
                     action_magnitude)


def all_claims(single: dict[str, list[Run]], two: dict[str, list[Run]]) -> list[Claim]:
    """C1-C6 from the single-agent and two-agent groups (setting name -> runs)."""
    return [c1_zero_violations(single.get("rasm", []), single.get("none", [])),
            c2_safe_overtakes(single.get("rasm", []), single.get("none", [])),
            c3_episode_length(two), c4_oscillation(two), c5_dominance(two), c6_action_magnitude(two)]
