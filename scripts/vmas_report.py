"""The VMAS navigation page (issue 30): collisions charged with pre-training, evaluation, constraint-model fit.

    python scripts/vmas_report.py multirun/reproduce/full/vmas_navigation --out docs/results   # -> vmas.md
    python scripts/reproduce.py --only vmas_navigation       # the runs, then this page (docs/results/vmas.md)

Writes ``<out>/vmas.md`` and ``<out>/figures/vmas_*.png``. Reads JSON (``run.json``, ``metrics.jsonl``,
``pretrain.json``) and each ``safety_model.pt`` with ``weights_only=True``; scores each model on fresh random
transitions of an env built from the run's recorded env settings (a second or two per distinct setting).
Unfinished runs are left out and listed; two runs of one (setting, seed) are refused.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

from safe_marl.cli import one_line_warnings, user_errors_exit
from safe_marl.report import find_runs
from safe_marl.report.markdown import read_notes, remove_partial_pages
from safe_marl.report.provenance import gather, stamp
from safe_marl.report.runs import check_lengths, finished_runs
from safe_marl.report.vmas import check_runs, write_vmas_page
from safe_marl.report.vmas_fit import FIT_STEPS, FreshData

DEFAULT_OUT = Path("outputs/report")


def _shown(path: str) -> str:
    """``path`` relative to the working directory where it lies under it (the page's command stays portable)."""
    full = Path(path).absolute()
    return os.path.relpath(full) if full.is_relative_to(Path.cwd()) else path


@user_errors_exit
def main(argv: list[str] | None = None) -> Path:
    one_line_warnings()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories, or folders above them")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"where vmas.md and figures/ go (default: "
                        f"{DEFAULT_OUT})")
    parser.add_argument("--notes-file", type=Path, help="a markdown file whose text goes to the page's head")
    parser.add_argument("--fit-steps", type=int, default=FIT_STEPS, help="fresh random transitions the constraint "
                        f"models are scored on (default: {FIT_STEPS})")
    args = parser.parse_args(argv)
    if args.fit_steps < 1:
        raise ValueError(f"--fit-steps must be >= 1, got {args.fit_steps}")
    notes = read_notes(args.notes_file)  # a missing file fails before anything is written
    runs, left_out = finished_runs(find_runs(args.runs))
    check_lengths(runs)
    check_runs(runs)
    command = "python scripts/vmas_report.py " + " ".join(shlex.quote(_shown(r)) for r in args.runs)
    command += f" --out {shlex.quote(_shown(str(args.out)))}"
    if args.notes_file is not None:
        command += f" --notes-file {shlex.quote(_shown(str(args.notes_file)))}"
    if args.fit_steps != FIT_STEPS:
        command += f" --fit-steps {args.fit_steps}"
    remove_partial_pages(args.out)
    page = write_vmas_page(args.out / "vmas.md", runs, left_out, command, notes, FreshData(args.fit_steps))
    stamp(page, gather(r.path for r in runs), command)
    print(f"{len(runs)} runs -> {page}")
    return page


if __name__ == "__main__":
    main(sys.argv[1:])
