"""The training loop of the thesis protocol: collect, store, update on schedule, evaluate, checkpoint."""

from __future__ import annotations

import time
import warnings
from collections import defaultdict
from pathlib import Path

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from tqdm.auto import tqdm

from safe_marl.algorithms.ddpg import DDPGAgents
from safe_marl.envs import ReachEnv
from safe_marl.safety import PretrainLog, SafetyLayer
from safe_marl.training.checkpoint import SETTINGS_FILE, prune_checkpoints, read_checkpoint, save_checkpoint
from safe_marl.training.episodes import EpisodeTracker
from safe_marl.training.evaluation import evaluate
from safe_marl.training.logging import MetricsSink
from safe_marl.training.settings import TrainSettings

COLLECTORS = ("sync", "multisync")
BUFFER_KEYS = [("agents", "observation"), ("agents", "action"), ("next", "agents", "observation"),
               ("next", "agents", "reward"), ("next", "agents", "done"), ("next", "agents", "terminated")]


class Trainer:
    """Runs ``settings.epochs`` epochs of the protocol for an agent group behind an optional safety layer.

    Args:
        env: the training env (batched over ``num_envs``).
        eval_env: the evaluation env (same arena).
        agents: actors, critics, losses and optimisers.
        safety: the safety layer, or ``None`` (the "Unsafe" policy).
        settings: epochs, steps and the update schedule.
        run_dir: where metrics and checkpoints go.
        sink: the metrics writer.
        seed: base seed (evaluation ``e`` reseeds the eval env with ``seed + 10_000 + e``).
        collector: ``"sync"`` (in process; exact resume) or ``"multisync"`` (``workers`` processes).
        workers: processes of the multisync collector.
        progress: show a tqdm bar.
    """

    def __init__(
        self,
        env: ReachEnv,
        eval_env: ReachEnv,
        agents: DDPGAgents,
        safety: SafetyLayer | None,
        settings: TrainSettings,
        run_dir: str | Path,
        sink: MetricsSink,
        seed: int = 0,
        collector: str = "sync",
        workers: int = 2,
        progress: bool = True,
    ):
        if collector not in COLLECTORS:
            raise ValueError(f"unknown collector {collector!r}; allowed: {', '.join(map(repr, COLLECTORS))}")
        self.env, self.eval_env, self.agents, self.safety = env, eval_env, agents, safety
        self.settings, self.run_dir, self.sink, self.seed = settings, Path(run_dir), sink, seed
        self.progress = progress
        self.policy = agents.policy(safety)
        self._remote_policy = collector != "sync"
        if collector == "sync":
            self.collector = Collector(env, self.policy, frames_per_batch=env.num_envs, total_frames=-1,
                                       track_traj_ids=False, auto_register_policy_transforms=False)
        else:
            make = env.factory()
            self.collector = MultiSyncCollector([make] * workers, self.policy, frames_per_batch=env.num_envs * workers,
                                                total_frames=-1, auto_register_policy_transforms=False)
        hp = agents.settings
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(hp.buffer_size), sampler=RandomSampler(),
                                             batch_size=hp.batch_size)
        self.tracker = EpisodeTracker(env.num_envs * (workers if collector == "multisync" else 1), env.n_agents)
        self.counters = {"frames": 0, "epoch": 0, "updates": 0, "violations": 0, "failures": 0, "infeasible": 0}
        self.utd_credit = 0.0
        self._window: dict[str, list] = defaultdict(list)
        self.last_batch = None  # the latest collected batch, for inspection

    # ------------------------------------------------------------------------------------------- schedule
    def _n_updates(self, lengths: torch.Tensor, frames: int) -> int:
        hp = self.agents.settings
        if len(self.buffer) < hp.update_after:
            return 0
        if hp.utd_ratio is not None:
            self.utd_credit += hp.utd_ratio * frames
            n = int(self.utd_credit)
            self.utd_credit -= n
            return n
        return int(lengths.clamp(max=hp.updates_per_episode).sum())

    # -------------------------------------------------------------------------------------------- metrics
    def _record(self, batch, returns, lengths, losses) -> None:
        w = self._window
        w["returns"].append(returns)
        w["lengths"].append(lengths)
        violating = (batch["next", "agents", "cost"] > 0).sum().item()
        self.counters["violations"] += violating
        self.counters["failures"] += int(batch["next", "terminated"].sum())
        w["violating"].append(violating)
        w["frames"].append(batch.numel())
        w["losses"] += losses
        if self.safety is not None:
            correction = batch["agents", "safety", "correction"]
            w["corrected"].append((correction > 1e-6).float().mean().item())
            w["correction_norm"].append(correction.mean().item())
            self.counters["infeasible"] += int(batch["agents", "safety", "infeasible"].sum())

    def _flush(self, elapsed: float) -> None:
        w, n = self._window, self.env.n_agents
        if not w["frames"]:
            return
        frames = sum(w["frames"])
        out = {"train/violations": sum(w["violating"]) / frames, "train/violations_cumulative":
               self.counters["violations"], "train/failures": self.counters["failures"],
               "train/updates": self.counters["updates"], "time/fps": frames / max(elapsed, 1e-9)}
        returns, lengths = torch.cat(w["returns"]), torch.cat(w["lengths"])
        if lengths.numel():
            out.update({f"train/episode_reward/agent_{i}": returns[:, i].mean().item() for i in range(n)})
            out["train/episode_length"] = lengths.float().mean().item()
        if w["losses"]:
            actor = torch.stack([a for a, _ in w["losses"]]).mean(0)
            critic = torch.stack([c for _, c in w["losses"]]).mean(0)
            out.update({f"train/actor_loss/agent_{i}": actor[i].item() for i in range(n)})
            out.update({f"train/critic_loss/agent_{i}": critic[i].item() for i in range(n)})
        if w["corrected"]:
            out["safety/correction_rate"] = sum(w["corrected"]) / len(w["corrected"])
            out["safety/correction_norm"] = sum(w["correction_norm"]) / len(w["correction_norm"])
            out["safety/infeasible"] = self.counters["infeasible"]
        self.sink.log(out, self.counters["frames"], self.counters["epoch"])
        self._window = defaultdict(list)

    def log_pretraining(self, log: PretrainLog) -> None:
        """Per-signal pre-training losses, one record per pre-training epoch (``epoch = -1``)."""
        for e, (train, ev) in enumerate(zip(log.train, log.eval)):
            rec = {f"safety/pretrain/train_loss/signal_{k}": v for k, v in enumerate(train)}
            rec.update({f"safety/pretrain/eval_loss/signal_{k}": v for k, v in enumerate(ev)})
            self.sink.log(rec, step=e, epoch=-1)

    # ------------------------------------------------------------------------------------------------ run
    def run(self, resume: str | Path | None = None) -> dict[str, float]:
        """Train to the end (from a checkpoint if ``resume``); return the last evaluation's metrics."""
        s = self.settings
        if resume is not None:
            self._load(resume)
        last_eval: dict[str, float] = {}
        total = s.epochs * s.steps_per_epoch
        bar = tqdm(total=total, initial=self.counters["frames"], desc="training", unit="step", mininterval=1.0,
                   disable=not self.progress, dynamic_ncols=True)
        iterator = iter(self.collector)
        window_start, window_frames = time.perf_counter(), 0
        for epoch in range(self.counters["epoch"], s.epochs):
            self.counters["epoch"] = epoch
            while self.counters["frames"] < (epoch + 1) * s.steps_per_epoch:
                self.agents.start.random.fill_(self.counters["frames"] < self.agents.settings.start_steps)
                batch = next(iterator)
                batch = batch.reshape(-1, batch.shape[-1])  # multisync stacks workers: (W, B, T) -> (W B, T)
                self.counters["frames"] += batch.numel()
                self.buffer.extend(batch.reshape(-1).select(*BUFFER_KEYS))
                returns, lengths = self.tracker.update(batch)
                losses = [self.agents.update(self.buffer.sample()) for _ in range(self._n_updates(lengths, batch.numel()))]
                self.counters["updates"] += len(losses)
                if self._remote_policy and (losses or self.counters["frames"] <= self.agents.settings.start_steps + batch.numel()):
                    self.collector.update_policy_weights_()  # workers hold copies: send weights and the start flag
                self._record(batch, returns, lengths, losses)
                self.last_batch = batch
                window_frames += batch.numel()
                bar.update(batch.numel())
                if window_frames >= s.log_every:
                    self._flush(time.perf_counter() - window_start)
                    window_start, window_frames = time.perf_counter(), 0
            self._flush(time.perf_counter() - window_start)
            last_eval = self._evaluate(epoch)
            bar.set_postfix(fps=f"{bar.format_dict.get('rate') or 0:.0f}", eval_reward=" ".join(
                f"{last_eval.get(f'eval/episode_reward/agent_{i}', float('nan')):.1f}" for i in range(self.env.n_agents)))
            self.counters["epoch"] = epoch + 1
            if (epoch + 1) % s.checkpoint_every == 0 or epoch + 1 == s.epochs:
                self._save()
            window_start, window_frames = time.perf_counter(), 0
        bar.close()
        self.collector.shutdown()
        return last_eval

    def _evaluate(self, epoch: int) -> dict[str, float]:
        random = self.agents.start.random.clone()
        self.agents.start.random.fill_(False)
        metrics = evaluate(self.eval_env, self.policy, self.settings.eval_steps, self.seed + 10_000 + epoch)
        self.agents.start.random.copy_(random)
        self.sink.log(metrics, self.counters["frames"], epoch)
        return metrics

    # ------------------------------------------------------------------------------------------ checkpoints
    def _state(self) -> dict:
        state = {
            "counters": dict(self.counters), "utd_credit": self.utd_credit, "agents": self.agents.state_dict(),
            "tracker": self.tracker.state_dict(), "env": self.env.arena_state(), "rng": torch.get_rng_state(),
            "n_agents": self.env.n_agents, "safety_model": None, "safety_config": None,
            "buffer_len": len(self.buffer),
        }
        if self.safety is not None:
            state["safety_model"] = self.safety.model.state_dict()
            state["safety_config"] = self.safety.model.config()
        return state

    def _save(self) -> None:
        carrier = getattr(self.collector, "_carrier", None)
        if carrier is None:
            return  # multisync: workers own the in-flight steps; no exact checkpoint
        content = self.buffer[: len(self.buffer)] if len(self.buffer) else None
        self.sink.flush()
        save_checkpoint(self.run_dir / "checkpoints" / f"epoch_{self.counters['epoch']:03d}", self._state(), content,
                        carrier, self.sink.path, settings_file=self.run_dir / SETTINGS_FILE)
        prune_checkpoints(self.run_dir, self.settings.keep_checkpoints)

    def _load(self, path: str | Path) -> None:
        checkpoint = read_checkpoint(path)
        state, content, carrier = checkpoint.state, checkpoint.buffer, checkpoint.carrier
        config = self.safety.model.config() if self.safety is not None else None
        if state["n_agents"] != self.env.n_agents or state["safety_config"] != config:
            raise ValueError(
                f"resume checkpoint {str(checkpoint.directory)!r} was made for {state['n_agents']} agent(s) with "
                f"safety model {(state['safety_config'] or {}).get('kind', 'none')!r}; this run has "
                f"{self.env.n_agents} agent(s) with {(config or {}).get('kind', 'none')!r}"
            )
        if getattr(self.collector, "_carrier", None) is None:
            raise ValueError("resume needs collector=sync (the multisync workers' in-flight steps are not saved)")
        if content is None and state.get("buffer_len", 0) > 0:
            warnings.warn(f"checkpoint {str(checkpoint.directory)!r} has no replay buffer (only the newest checkpoint "
                          "keeps it): training goes on with an empty buffer, not as an exact continuation",
                          stacklevel=2)
        self.counters, self.utd_credit = dict(state["counters"]), state["utd_credit"]
        self.agents.load_state_dict(state["agents"])
        if self.safety is not None:
            self.safety.model.load_state_dict(state["safety_model"])
        self.tracker.load_state_dict(state["tracker"])
        self.env.load_arena_state(state["env"])
        if content is not None:
            self.buffer.extend(content)
        self.collector._carrier.update(carrier)
        torch.set_rng_state(state["rng"])
        if self.sink.path.stat().st_size == 0:  # a sink that already holds the history (scripts/train.py) keeps it
            self.sink.restore(checkpoint.metrics_file)
