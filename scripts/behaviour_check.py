"""Does a change keep every number? Save every study's behaviour fingerprint, change the code, compare.

    python scripts/behaviour_check.py --save multirun/behaviour.json      # before the change
    python scripts/behaviour_check.py --compare multirun/behaviour.json   # after it: exit 1 if any differs

The studies are the reproduction's (``scripts/reproduce.py``) and a few more that cover what those leave out: the
other collection path (TorchRL's collector), TorchRL's losses, TD3, and the Lagrangian learners at three agents.
(Not the multi-process collector: it writes no checkpoint, so it has no golden run.) A refactor must leave every line ``same``; a line ``differs`` names the golden runs
whose bytes changed. Fingerprints are cached per source (``--cache``), so an unchanged tree answers at once.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from reproduce import STUDIES

from safe_marl.cli import user_errors_exit
from safe_marl.diskio import write_text_atomic
from safe_marl.fingerprint import fingerprints
from safe_marl.reproduction import ROOT, Study
from safe_marl.training.threads import usable_cores

EXTRA = (
    Study("paths_torchrl_collector", "thesis_two", {"safety": "rsgsm,joint", "collector": "torchrl"}),
    Study("paths_torchrl_loss", "thesis_two", {"safety": "rsgsm", "loss": "torchrl"}),
    Study("paths_td3", "thesis_two", {"safety": "rsgsm", "algo": "td3"}),
    Study("paths_lagrangian_three", "baselines", {"agents": "3", "+baseline": "iddpg_lag,maddpg_lag"}),
)


def _read(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            saved = json.load(f)
    except (OSError, ValueError) as exc:
        raise ValueError(f"--compare {path}: not a readable JSON file of saved fingerprints ({exc})") from None
    if not isinstance(saved, dict) or not all(isinstance(v, dict) and "fingerprint" in v for v in saved.values()):
        raise ValueError(f"--compare {path}: expected {{study: {{fingerprint, golden}}}} as --save writes it")
    return saved


@user_errors_exit
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--save", type=Path, help="write today's fingerprints here")
    action.add_argument("--compare", type=Path, help="compare today's fingerprints with these")
    parser.add_argument("--cache", type=Path, default=ROOT / "multirun" / "reproduce" / ".fingerprints")
    parser.add_argument("--jobs", type=int, default=usable_cores())
    args = parser.parse_args(argv)
    saved = _read(args.compare) if args.compare else None
    records = fingerprints([*STUDIES, *EXTRA], args.cache, jobs=args.jobs, log=lambda m: print(m, file=sys.stderr))
    today = {name: {"fingerprint": r["fingerprint"], "golden": r["golden"]} for name, r in records.items()}
    if args.save:
        write_text_atomic(args.save, json.dumps(today, indent=1, sort_keys=True) + "\n", "the fingerprints")
        print(f"{len(today)} studies' fingerprints -> {args.save}")
        return 0
    differ = 0
    for name, now in today.items():
        then = saved.get(name)
        if then is None:
            print(f"{name:<26} {now['fingerprint']}  new (not in {args.compare})")
        elif then["fingerprint"] == now["fingerprint"]:
            print(f"{name:<26} {now['fingerprint']}  same")
        else:
            differ += 1
            runs = sorted(k for k, v in now["golden"].items() if then.get("golden", {}).get(k) != v)
            print(f"{name:<26} {now['fingerprint']}  differs (was {then['fingerprint']}; golden runs: "
                  f"{', '.join(runs) or 'none: settings or versions'})")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
