"""Runs by protocol variant: the thesis text, its original code, and ablations that flip one family of rows.

A run's ``run.json`` records the choice (``text`` or ``code``) of every family of DESIGN §6 rows under
``"protocol"`` (older runs without it count as ``text``). A variant is named by its base protocol and the families
that differ from it: ``"code"``, ``"code, reward=text"``, ``"text, geometry=code"``.
"""

from __future__ import annotations

from collections import defaultdict

from safe_marl.report.claims import EVIDENCE, Claim, all_claims
from safe_marl.report.runs import Run, group
from safe_marl.training.records import FAMILIES

ROWS = {"reward": "1", "clipping": "2", "geometry": "3-6, 20", "observation": "7", "stored_observation": "8",
        "init": "9", "safety_model": "10-11, 22", "learner": "12-15, 22", "evaluation": "19, 21"}


def families(run: Run) -> dict[str, str]:
    """``{family: "text" | "code"}`` for every family (missing entries are ``text``, the default)."""
    recorded = run.info.get("protocol") or {}
    return {f: str(recorded.get(f, "text")) for f in FAMILIES}


def variant(run: Run) -> str:
    """The run's protocol variant: the majority protocol, then the families that differ from it."""
    choice = families(run)
    code = sum(v == "code" for v in choice.values())
    base = "code" if code * 2 > len(FAMILIES) else "text"
    flipped = [f"{f}={v}" for f, v in choice.items() if v != base]
    return ", ".join([base, *flipped])


def evaluations(runs: list[Run]) -> tuple[str, list[str]]:
    """The semantics of the runs' own evaluation (``train.eval_observation`` in ``run.json``, ``"fresh"`` where
    not recorded; one for all of them) and the other semantics that every run measured too (``train.eval_both``)."""
    train = [(r.info.get("config") or {}).get("train") or {} for r in runs]
    own = {str(t.get("eval_observation", "fresh")) for t in train}
    if len(own) != 1:
        raise ValueError(f"runs of one variant evaluated under different train.eval_observation: {sorted(own)}")
    semantics = own.pop()
    other = "fresh" if semantics == "frozen_target" else "frozen_target"
    both = bool(runs) and all(t.get("eval_both", False) for t in train)
    return semantics, [other] if both else []


def by_variant(runs: list[Run]) -> dict[str, list[Run]]:
    """Runs grouped by :func:`variant`, ``text`` and ``code`` first, then ablations in family order."""
    out: dict[str, list[Run]] = defaultdict(list)
    for run in runs:
        out[variant(run)].append(run)

    def order(name: str) -> tuple:
        base, *flipped = name.split(", ")
        family = flipped[0].split("=")[0] if flipped else ""
        return (len(flipped), base != "text", FAMILIES.index(family) if family in FAMILIES else len(FAMILIES), name)

    return {name: out[name] for name in sorted(out, key=order)}


def claims_by_variant(runs: list[Run]) -> dict[str, list[Claim]]:
    """C1-C6 for every variant (single-agent runs feed C1-C2, two-agent runs C3-C6)."""
    result = {}
    for name, members in by_variant(runs).items():
        groups = group(members)
        single = {s: r for (a, s), r in groups.items() if a == 1}
        two = {s: r for (a, s), r in groups.items() if a == 2}
        result[name] = all_claims(single, two)
    return result


def _cell(claim: Claim) -> str:
    if claim.verdict.startswith("not measured"):
        return "–"
    return f"**{claim.verdict}**" + (f": {claim.headline}" if claim.headline else "")


def side_by_side(claims: dict[str, list[Claim]], variants: tuple[str, ...] = ("text", "code"),
                 headers: dict[str, str] | None = None) -> list[str]:
    """Markdown table: one row per claim with what its verdict rests on, one column per entry of ``variants``
    found in ``claims`` (a variant, or a variant's claims under another evaluation), headed by ``headers``
    (default ``protocol=<name>``)."""
    present = [v for v in variants if v in claims]
    if not present:
        return []
    headers = headers or {}
    lines = ["| claim | rests on | " + " | ".join(headers.get(v, f"protocol={v}") for v in present) + " |",
             "|---" * (len(present) + 2) + "|"]
    for i, claim in enumerate(claims[present[0]]):
        lines.append(f"| **{claim.key}** {claim.text} | {EVIDENCE.get(claim.key, '')} | "
                     + " | ".join(_cell(claims[v][i]) for v in present) + " |")
    return lines


def ablation_rows(claims: dict[str, list[Claim]], base: str) -> list[str]:
    """``base`` and its one-family flips (``"code"``, ``"code, reward=text"``, ...), in ``claims``' order."""
    return [v for v in claims if v == base or v.startswith(base + ", ")]


def ablation_table(claims: dict[str, list[Claim]], base: str, base_claims: list[Claim] | None = None,
                   others: dict[str, dict[str, list[Claim]]] | None = None) -> list[str]:
    """Markdown table: one row per variant of ``base`` (itself first), one column per measured claim.

    Args:
        base_claims: the base row's claims in place of ``claims[base]`` (e.g. on the seeds the flips ran).
        others: column label -> {variant: claims under another evaluation}; each adds a column for every claim
            that rests on evaluations (:data:`~safe_marl.report.claims.EVIDENCE`), where every row has it.
    """
    rows = ablation_rows(claims, base)
    if len(rows) < 2:
        return []
    table = {**claims, base: base_claims or claims[base]}
    measured = [i for i in range(len(table[rows[0]]))
                if any(not table[v][i].verdict.startswith("not measured") for v in rows)]
    keys = [table[rows[0]][i].key for i in measured]
    extra = [(name, i, by) for name, by in (others or {}).items() if all(v in by for v in rows)
             for i in measured if EVIDENCE.get(table[rows[0]][i].key, "").startswith("evaluation")]
    heads = keys + [f"{table[rows[0]][i].key} ({name})" for name, i, _ in extra]
    lines = ["| variant | rows | seeds | " + " | ".join(heads) + " |", "|---" * (len(heads) + 3) + "|"]
    for v in rows:
        flipped = v.split(", ")[1:]
        rows_cell = ", ".join(ROWS.get(f.split("=")[0], "?") for f in flipped) or "–"
        seeds = max((len(table[v][i].per_seed) for i in measured), default=0)  # seeds with every setting
        cells = [_cell(table[v][i]) for i in measured] + [_cell(by[v][i]) for _, i, by in extra]
        lines.append(f"| {v} | {rows_cell} | {seeds} | " + " | ".join(cells) + " |")
    return lines


def drivers(claims: dict[str, list[Claim]], base: str, base_claims: list[Claim] | None = None) -> list[str]:
    """One markdown bullet per measured claim: its verdict under ``base`` (``base_claims`` in place of
    ``claims[base]``, as in :func:`ablation_table`) and every flip that changes it.

    Mechanical on purpose: the sentences only restate the ablation table, so they cannot say more than it shows.
    """
    rows = [v for v in claims if v.startswith(base + ", ")]
    if base not in claims or not rows:
        return []
    out = []
    for i, claim in enumerate(base_claims or claims[base]):
        if claim.verdict.startswith("not measured"):
            continue
        measured = [(v.split(", ", 1)[1], claims[v][i]) for v in rows
                    if not claims[v][i].verdict.startswith("not measured")]
        changed = [(flip, c) for flip, c in measured if c.verdict != claim.verdict]
        head = f"- **{claim.key}** under protocol={base}: **{claim.verdict}** ({claim.headline})."
        if not measured:
            out.append(f"{head} The ablation has no runs that measure it.")
        elif changed:
            out.append(f"{head} Changed by {len(changed)} of {len(measured)} flips: "
                       + "; ".join(f"{flip} gives **{c.verdict}** ({c.headline})" for flip, c in changed) + ".")
        else:
            out.append(f"{head} No single flip changes the verdict ({len(measured)} flips measured).")
    return out
