"""Run golden runs (short, fixed-seed runs) in one process and print what each made, as one JSON object.

    python scripts/golden.py --spec spec.json --work DIR [--code-root TREE]

``spec.json`` is ``{"configs": {key: [override, ...]}, "runs": [{"name": ..., "overrides": [...]}]}``. Each
config is composed and its digest taken (:func:`digest_config`: the settings a run would train with). Each run
trains its first epoch, checkpoints,
and is resumed to its last one, as ``scripts/train.py`` would run it; then its digest is taken
(:func:`digest_run`). The code is that of ``--code-root`` (default: this tree): its ``scripts/train.py``,
``conf/`` and ``safe_marl`` (put first on ``sys.path``), so the same driver fingerprints an older checkout.
That is why this file imports nothing of ``safe_marl`` itself, and leans on only what every version of the
training script has had since the settings became structured configs: ``train(cfg, run_dir)`` and ``resume=``.

Prints ``{"configs": {key: hex}, "runs": {name: {"digest": hex, "seconds": s, "phases": {phase: s}}}}`` on the
last line of stdout (the phases: the training loop's collection, updates and evaluation, and ``before_loop``).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import sys
import time
from pathlib import Path

# metrics that measure the machine, not the run: left out of the digest
CLOCK_KEYS = ("time/",)
# settings that change how a run reports itself, never its numbers: left out of a config's digest
PHASES = ("collection", "updates", "evaluation")  # the training loop's seconds that timing.json splits out
NOT_RESULT_SETTINGS = ("study", "progress", "logger", "update_threads", "resume")


def _update_value(digest, value) -> None:
    """Feed ``value`` (a tensor or plain container, as ``torch.load(weights_only=True)`` returns) to ``digest``
    in a canonical order: dict keys sorted, tensors as dtype, shape and bytes."""
    import torch

    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        digest.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(value, dict):
        digest.update(b"{")
        for key in sorted(value, key=repr):
            digest.update(repr(key).encode() + b":")
            _update_value(digest, value[key])
        digest.update(b"}")
    elif isinstance(value, (list, tuple)):
        digest.update(b"[")
        for item in value:
            _update_value(digest, item)
        digest.update(b"]")
    else:
        digest.update(repr(value).encode())


def _tensor_file(digest, path: Path) -> None:
    import torch

    digest.update(path.name.encode())
    if path.is_file():
        _update_value(digest, torch.load(path, map_location="cpu", weights_only=True))


def digest_run(run_dir: Path) -> str:
    """SHA-256 of what a run made: its metrics (every record, clock readings left out), the newest checkpoint's
    state (networks, optimisers, counters, RNG states) and the pre-trained safety model."""
    digest = hashlib.sha256()
    with open(run_dir / "metrics.jsonl", encoding="utf-8") as f:
        for line in f:
            record = {k: v for k, v in json.loads(line).items() if not k.startswith(CLOCK_KEYS)}
            digest.update(json.dumps(record, sort_keys=True).encode() + b"\n")
    checkpoints = sorted((run_dir / "checkpoints").glob("epoch_[0-9]*[0-9]"))
    if not checkpoints:
        raise RuntimeError(f"golden run {run_dir} wrote no checkpoint")
    _tensor_file(digest, checkpoints[-1] / "state.pt")
    _tensor_file(digest, run_dir / "safety_model.pt")
    return digest.hexdigest()


def _timing(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "timing.json").read_text())
    except (OSError, ValueError):
        return {}


def digest_config(cfg) -> str:
    """SHA-256 of a composed config as the run would read it (interpolations resolved), less
    :data:`NOT_RESULT_SETTINGS` and the settings added later that hold their neutral value
    (``safe_marl.training.records.FINGERPRINT_NEUTRAL``)."""
    from omegaconf import OmegaConf

    from safe_marl.training import records

    # an older checkout (``--migrate``) predates the list, and the settings on it
    neutral_settings = getattr(records, "FINGERPRINT_NEUTRAL", {})
    plain = {k: v for k, v in OmegaConf.to_container(cfg, resolve=True).items() if k not in NOT_RESULT_SETTINGS}
    for dotted, neutral in neutral_settings.items():
        *parents, leaf = dotted.split(".")
        node = plain
        for key in parents:
            node = node.get(key) if isinstance(node, dict) else None
        if isinstance(node, dict) and leaf in node and node[leaf] == neutral:
            del node[leaf]
    return hashlib.sha256(json.dumps(plain, sort_keys=True, default=repr).encode()).hexdigest()


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", type=Path, required=True)
    parser.add_argument("--work", type=Path, required=True, help="an empty folder for the runs")
    parser.add_argument("--code-root", type=Path, default=Path(__file__).resolve().parents[1])
    args = parser.parse_args(argv)
    code = args.code_root.resolve()
    sys.path.insert(0, str(code))
    import torch
    from hydra import compose, initialize_config_dir

    found = importlib.util.spec_from_file_location("golden_train_script", code / "scripts" / "train.py")
    script = importlib.util.module_from_spec(found)
    found.loader.exec_module(script)
    if hasattr(script, "register_configs"):
        script.register_configs()
    torch.set_num_threads(1)
    spec = json.loads(args.spec.read_text())
    out = {"configs": {}, "runs": {}}
    with initialize_config_dir(config_dir=str(code / "conf"), version_base="1.3"):
        for key, overrides in spec.get("configs", {}).items():
            out["configs"][key] = digest_config(compose("config", overrides=[*overrides, "hydra.mode=RUN"]))
        for run in spec.get("runs", []):
            folder = args.work / run["name"]
            overrides = [*run["overrides"], "hydra.mode=RUN", "progress=false", "update_threads=1", "logger=none"]
            t0 = time.perf_counter()
            script.train(compose("config", overrides=[*overrides, "train.epochs=1"]), folder)
            first, t1 = _timing(folder), time.perf_counter()
            script.train(compose("config", overrides=[*overrides, f"resume={folder}"]), folder)
            second = _timing(folder)
            phases = {k: first.get(k, 0.0) + second.get(k, 0.0) for k in PHASES}
            # the first command's time outside its training loop: setup, pre-training and its quality check
            phases["before_loop"] = max(t1 - t0 - first.get("total", 0.0), 0.0)
            phases["pretrained"] = "safety/pretrain/" in (folder / "metrics.jsonl").read_text()
            out["runs"][run["name"]] = {"digest": digest_run(folder), "seconds": time.perf_counter() - t0,
                                        "phases": phases}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
