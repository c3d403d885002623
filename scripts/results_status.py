"""Is every committed results page what today's code would make? One line per page; exit 1 when any is stale.

    python scripts/results_status.py                        # docs/results against today's fingerprints
    python scripts/results_status.py --results DIR          # another results tree
    python scripts/results_status.py --fingerprints FP.json # today's fingerprints given ({study: fingerprint})

A page is *current* when every study it records (``provenance.json`` beside it, written with the page) has the
behaviour fingerprint today's code gives it (``safe_marl/fingerprint.py``), and *stale* otherwise: the line names
the studies that differ. Today's fingerprints come from the golden runs of the studies the pages name (a few
minutes the first time for a source, then from the cache under ``multirun/reproduce/.fingerprints``). Like
``git diff --exit-code``: exit 0 when every page is current, 1 when any is stale, 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from reproduce import STUDIES

from safe_marl.cli import user_errors_exit
from safe_marl.report.provenance import page_states, studies_named
from safe_marl.reproduction import ROOT
from safe_marl.training.threads import usable_cores


def current_fingerprints(path: Path | None, wanted: set[str], cache: Path) -> dict[str, str]:
    if path is not None:
        try:
            with open(path, encoding="utf-8") as f:
                given = json.load(f)
        except (OSError, ValueError) as exc:
            raise ValueError(f"--fingerprints {path}: not a readable JSON file ({exc})") from None
        if not isinstance(given, dict) or not all(isinstance(v, str) for v in given.values()):
            raise ValueError(f"--fingerprints {path}: expected {{study: fingerprint}} with string values")
        return given
    from safe_marl.fingerprint import fingerprints

    studies = [s for s in STUDIES if s.name in wanted]
    records = fingerprints(studies, cache, jobs=usable_cores(), log=lambda m: print(m, file=sys.stderr))
    return {name: rec["fingerprint"] for name, rec in records.items()}


@user_errors_exit
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=ROOT / "docs" / "results", help="the pages' folder")
    parser.add_argument("--fingerprints", type=Path, help="today's fingerprints as a JSON file, instead of "
                        "running the golden runs")
    parser.add_argument("--cache", type=Path, default=ROOT / "multirun" / "reproduce" / ".fingerprints",
                        help="where measured fingerprints are kept")
    args = parser.parse_args(argv)
    if not args.results.is_dir():
        raise ValueError(f"--results {args.results}: not a folder")
    current = current_fingerprints(args.fingerprints, studies_named(args.results), args.cache)
    states = page_states(args.results, current)
    width = max((len(s.page) for s in states), default=0)
    for s in states:
        print(f"{s.page:<{width}}  {'current' if s.current else 'stale'}" + (f"  {s.why}" if s.why else ""))
    return 0 if all(s.current for s in states) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
