"""Constraint-model quality after pre-training, against the arena's exact gradients (safe_marl.safety.quality).

    python scripts/bench_pretrain_quality.py                          # thesis schedule vs the converged preset
    python scripts/bench_pretrain_quality.py --preset default --models rsgsm --set epochs=50 lr=1e-3
    python scripts/bench_pretrain_quality.py --preset code --set post_step_positions=true \
        --layer inputs=positions init=thesis_code                     # the safety model as the original code ran

Prints one table per (preset, model): per signal the sign accuracy, cosine, relative error, MSE beside the
exact linearisation's, the best this kind can reach and g = 0's; writes bench_results/bench_pretrain_quality.json.
The presets are conf/safety/pretrain/<name>.yaml, composed as the training script does.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from safe_marl.envs import ReachEnv
from safe_marl.safety import PretrainSettings, build_safety_layer
from safe_marl.structured_configs import register_configs

CONF = Path(__file__).resolve().parents[1] / "conf"
FIELDS = ("sign_accuracy", "cosine", "relative_error", "mse", "exact_mse", "best_mse", "zero_mse",
          "rival_sign_accuracy", "rival_cosine")


def settings_from(preset: str, seed: int, overrides: list[str]) -> PretrainSettings:
    """``conf/safety/pretrain/<preset>.yaml`` as the training script composes it, with ``key=value`` overrides."""
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", [f"seed={seed}", "safety=rsgsm", f"safety/pretrain={preset}",
                                 *(f"safety.pretrain.{item}" for item in overrides)])
    return instantiate(cfg.safety.pretrain)


def markdown(results: list[dict]) -> str:
    """One row per (preset, model): box rows' worst, then each separation row's sign accuracy and cosine."""
    lines = ["| schedule | model | box sign acc. (min) | sep. sign acc. | sep. cosine | sep. MSE / best / g=0 (x1e-5) "
             "| unconverged |", "|---|---|---|---|---|---|---|"]
    for r in results:
        q, sep = r["quality"], slice(4, None)
        fmt = lambda xs: " / ".join(f"{x:.3f}" for x in xs)  # noqa: E731
        mse = " / ".join(f"{sum(q[k][sep]) / len(q[k][sep]) * 1e5:.2f}" for k in ("mse", "best_mse", "zero_mse"))
        unconverged = [k for k, (i, c) in enumerate(zip(q["identifiable"], q["converged"])) if i and not c]
        lines.append(f"| {r['preset']} | {r['model']} | {min(q['sign_accuracy'][:4]):.3f} | {fmt(q['sign_accuracy'][sep])} "
                     f"| {fmt(q['cosine'][sep])} | {mse} | {unconverged or '-'} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", nargs="+", default=["default", "converged"])
    parser.add_argument("--models", nargs="+", default=["rasm", "rsgsm", "rgsm"])
    parser.add_argument("--agents", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", nargs="*", default=[], help="PretrainSettings overrides, key=value")
    parser.add_argument("--layer", nargs="*", default=[], help="build_safety_layer keywords, key=value (inputs, init)")
    parser.add_argument("--out", type=Path, default=Path("bench_results/bench_pretrain_quality.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = []
    for preset in args.preset:
        settings = settings_from(preset, args.seed, args.set)
        for model in args.models:
            torch.manual_seed(args.seed)
            env = ReachEnv(n_agents=args.agents, num_envs=20, seed=args.seed)
            start = time.perf_counter()
            layer_kwargs = dict(item.split("=", 1) for item in args.layer)
            _, log = build_safety_layer(env, model=model, pretrain=settings, progress=False, **layer_kwargs)
            seconds = time.perf_counter() - start
            q = log.quality
            print(f"\n{preset} {model} N={args.agents} seed={args.seed}: {seconds:.1f} s, "
                  f"unconverged heads {q.unconverged}  ({settings}, {layer_kwargs})")
            for name in FIELDS:
                values = getattr(q, name)
                if values is not None:
                    print(f"  {name:20s} " + " ".join(f"{v:9.3g}" for v in values))
            results.append({"preset": preset, "model": model, "agents": args.agents, "seed": args.seed,
                            "seconds": seconds, "settings": asdict(settings), "layer": layer_kwargs, "quality": asdict(q)})
    print("\n" + markdown(results))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
