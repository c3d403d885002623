"""Figures 4.1-4.8 over seeds and a markdown report of the thesis's claims C1-C6, from run directories.

    python scripts/report.py multirun/thesis_single multirun/thesis_two --out docs/results
    python scripts/report.py multirun/my_sweep                  # -> outputs/report/ (not a committed folder)

Two runs of the same (agents, setting, seed) are refused: pass the folders of one of them only.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from safe_marl.cli import user_errors_exit
from safe_marl.report import all_claims, check_distinct, draw_all, find_runs, group, write_report

DEFAULT_OUT = Path("outputs/report")


@user_errors_exit
def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories, or folders above them (e.g. a multirun sweep)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"where report.md and figures/ go "
                        f"(default: {DEFAULT_OUT})")
    parser.add_argument("--notes", default="", help="free text for the report's head (e.g. the sweeps' wall time)")
    args = parser.parse_args(argv)
    runs = find_runs(args.runs)
    check_distinct(runs)
    groups = group(runs)
    single = {s: r for (a, s), r in groups.items() if a == 1}
    two = {s: r for (a, s), r in groups.items() if a == 2}
    figures = draw_all(single, two, args.out / "figures")
    command = "python scripts/report.py " + " ".join(shlex.quote(r) for r in args.runs) + f" --out {args.out}"
    report = write_report(args.out / "report.md", all_claims(single, two), groups, figures, command, args.notes)
    print(f"{sum(len(r) for r in groups.values())} runs, {len(figures)} figures -> {report}")
    for line in report.read_text().splitlines():
        if line.startswith("| **C"):
            print("  " + line.split("|")[1].strip().split("**")[1] + ": " + line.split("|")[2].strip().strip("*"))
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
