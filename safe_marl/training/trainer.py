"""The training loop of the thesis protocol: collect, store, update on schedule, evaluate, checkpoint."""

from __future__ import annotations

import time
import warnings
from collections import Counter, defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase

from safe_marl.algorithms import DDPGAgents, TorchRLAgents
from safe_marl.contract import GROUP as AGENTS
from safe_marl.diskio import write_json_atomic
from safe_marl.progress import progress_bar
from safe_marl.safety import PretrainLog, SafetyLayer
from safe_marl.training.checkpoint import SETTINGS_FILE, prune_checkpoints, read_checkpoint, save_checkpoint
from safe_marl.training.episodes import CostUnits, EpisodeTracker
from safe_marl.training.evaluation import evaluate
from safe_marl.training.logging import MetricsSink
from safe_marl.training.loop import CollectorSteps, Step, StepPath, actor_of, updater_of
from safe_marl.training.replay import ReplayBuffer
from safe_marl.training.settings import VIOLATION_DEPTH, TrainSettings
from safe_marl.training.threads import UpdateThreads
from safe_marl.training.timing import PhaseTimes, load_average
from safe_marl.training.torchrl_replay import TorchRLReplay

COLLECTORS = ("sync", "torchrl", "multisync")


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block on ``n`` torch CPU threads, then restore the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _arena_only(env, attribute: str, setting: str):
    """``env.<attribute>``, which a setting of the original code's protocol needs: refused in one line on an env
    that has none."""
    if not hasattr(env, attribute):
        raise ValueError(f"{setting} needs the reach arena's {attribute}, which {type(env).__name__} does not have")
    return getattr(env, attribute)


class Trainer:
    """Runs ``settings.epochs`` epochs of the protocol for an agent group behind an optional safety layer.

    ``collector="sync"`` steps the env batch in this process on the lean path of :mod:`safe_marl.stepping`
    (exact resume, staggered starts); ``"torchrl"`` through TorchRL's ``Collector`` in this process (exact
    resume; no staggered start); ``"multisync"`` steps ``workers`` copies of it in worker processes through
    TorchRL's ``MultiSyncCollector`` (no exact checkpoint; the start is not staggered).

    The learner's ``stack`` picks the replay: ``"fused"`` (:class:`~safe_marl.algorithms.DDPGAgents`) the
    preallocated :class:`ReplayBuffer`, ``"torchrl"`` (:class:`~safe_marl.algorithms.TorchRLAgents`) TorchRL's
    own buffer (:class:`~safe_marl.training.torchrl_replay.TorchRLReplay`).

    Args:
        env: the training env (batched over ``num_envs``).
        eval_env: the evaluation env (same arena).
        agents: actors, critics, losses and optimisers (either learner).
        safety: the safety layer, or ``None`` (the "Unsafe" policy).
        settings: epochs, steps and the update schedule.
        run_dir: where metrics, checkpoints and ``timing.json`` (seconds per phase) go.
        sink: the metrics writer.
        seed: base seed (evaluation ``e`` reseeds the eval env with ``seed + 10_000 + e``).
        collector: ``"sync"``, ``"torchrl"`` or ``"multisync"``.
        workers: processes of the multisync collector.
        progress: show a tqdm bar.
        update_threads: torch CPU threads for the learner's updates (their batched matmuls are the one part
            that more threads speed up; the rest runs on the caller's thread count): a fixed count, or an
            :class:`UpdateThreads` that chooses between 1 and its ``most`` by measurement.

    Raises:
        ValueError: an unknown ``collector``; ``train.eval_env="training"`` with another collector than
            ``"sync"`` or on an env without ``set_episode_steps``; ``train.store_post_step_positions`` on an env
            without ``observation_position_index`` (both: the reach arena's).
    """

    def __init__(
        self,
        env: EnvBase,
        eval_env: EnvBase,
        agents: DDPGAgents | TorchRLAgents,
        safety: SafetyLayer | None,
        settings: TrainSettings,
        run_dir: str | Path,
        sink: MetricsSink,
        seed: int = 0,
        collector: str = "sync",
        workers: int = 2,
        progress: bool = True,
        update_threads: int | UpdateThreads = 1,
    ):
        if collector not in COLLECTORS:
            raise ValueError(f"unknown collector {collector!r}; allowed: {', '.join(map(repr, COLLECTORS))}")
        if not isinstance(update_threads, UpdateThreads):
            update_threads = UpdateThreads(update_threads, adaptive=False)
        hp = agents.settings  # DDPGSettings has refused replay='per_agent' with a centralised critic
        self.env, self.eval_env, self.agents, self.safety = env, eval_env, agents, safety
        self.settings, self.run_dir, self.sink, self.seed = settings, Path(run_dir), sink, seed
        self.progress, self.update_threads = progress, update_threads
        act = actor_of(agents)
        self._update = updater_of(agents)
        if collector == "sync":
            self.path = StepPath(env, act, safety, hp.noise_std, stagger=settings.stagger,
                                 direct_start=hp.random_start == "direct")
            self.collector = None
            num_envs = env.num_envs
        elif collector == "torchrl":
            self.policy = agents.policy(safety)
            with torch.random.fork_rng(devices=[]):  # building it runs the policy once: the run's draws stay as they are
                self.collector = Collector(env, self.policy, frames_per_batch=env.num_envs, total_frames=-1,
                                           auto_register_policy_transforms=False)
            self.path = CollectorSteps(self.collector, agents.start.random, env.n_agents)
            num_envs = env.num_envs
        else:
            make = env.factory()
            # a strong reference: the collector's weight updates read the policy through a weak one
            self.policy = agents.policy(safety)
            self.collector = MultiSyncCollector([make] * workers, self.policy,
                                                frames_per_batch=env.num_envs * workers, total_frames=-1,
                                                auto_register_policy_transforms=False)
            self.path = CollectorSteps(self.collector, agents.start.random, env.n_agents)
            num_envs = env.num_envs * workers
        settings.check_eval_env(collector)
        if settings.eval_env == "training":
            _arena_only(env, "set_episode_steps", "train.eval_env=training")
        frozen = settings.eval_observation == "frozen_target"
        # DESIGN §6 rows 19 and 21: what the evaluated policy reads and which env it runs on
        self.eval_path = StepPath(env if settings.eval_env == "training" else eval_env, act, safety,
                                  frozen_target=frozen)
        self.other_eval = None  # (metric prefix, path) of eval_both's second evaluation
        if settings.eval_both:
            other = "fresh" if frozen else "frozen_target"
            self.other_eval = f"eval_{other}", StepPath(eval_env, act, safety, frozen_target=not frozen)
        # train.eval_noisy: the evaluated policy with the training's noise, on the separate eval env
        self.noisy_eval = StepPath(eval_env, act, safety, hp.noise_std) if settings.eval_noisy else None
        self.lagrangian = agents.multiplier is not None
        if agents.stack == "torchrl":
            self.buffer = TorchRLReplay(hp.buffer_size, env.n_agents, env.device)
        else:
            obs_dim = env.full_observation_spec[AGENTS, "observation"].shape[-1]
            act_dim = env.full_action_spec[AGENTS, "action"].shape[-1]
            self.buffer = ReplayBuffer(hp.buffer_size, env.n_agents, obs_dim, act_dim, hp.replay, env.device,
                                       cost=self.lagrangian)
        # episode costs (summed per agent): logged for every learner, and the Lagrangian multipliers' input
        self.tracker = EpisodeTracker(num_envs, env.n_agents, env.device, track_extra=True, extra_mean=False)
        self.cost_units = CostUnits(num_envs, env.n_agents, env.device) if settings.cost_units else None
        self.counters = {"frames": 0, "epoch": 0, "updates": 0, "violations": 0, "failures": 0, "infeasible": 0,
                         "deep_violations": 0, "depth_max": 0.0}
        self.utd_credit = 0.0
        self.times = PhaseTimes()
        self.schedule: Counter[int] = Counter()  # iterations by the number of updates they ran
        self._positions = (_arena_only(env, "observation_position_index", "train.store_post_step_positions=true")
                           if settings.store_post_step_positions else None)
        self._window: dict[str, list] = defaultdict(list)
        self.last_step: Step | None = None  # the latest step of the env batch, for inspection

    @property
    def last_batch(self):
        """The latest TorchRL batch of the multisync collector (``None`` on the lean path)."""
        return getattr(self.path, "last_batch", None)

    # ------------------------------------------------------------------------------------------- schedule
    def _n_updates(self, lengths: torch.Tensor, frames: int) -> int:
        hp = self.agents.settings
        if len(self.buffer) < hp.updates_from or (hp.utd_ratio is None and not lengths.numel()):
            return 0
        if hp.utd_ratio is not None:
            self.utd_credit += hp.utd_ratio * frames
            n = int(self.utd_credit)
            self.utd_credit -= n
            return n
        return int(lengths.clamp(max=hp.updates_per_episode).sum())

    def _sampled_update(self):
        return self._update(self.buffer.sample(self.agents.settings.batch_size))

    def _store(self, step: Step, cost: torch.Tensor | None) -> None:
        """Write the step's transitions (with the learner's ``cost`` ``(B, N, 1)`` where it learns one)."""
        observation = step.observation
        if self._positions is not None:  # DESIGN §6 row 8: the original code's stored "observation"
            observation = observation.index_copy(-1, self._positions, step.next_observation[..., self._positions])
        # the lean path's step tensors are fresh each step, so their copy can wait for the next sample; a
        # collector's batches may be reused buffers, written at once
        self.buffer.extend(observation, step.action, step.reward, step.next_observation, step.agent_terminated,
                           step.agent_done, defer=isinstance(self.path, StepPath), cost=cost)

    def _cost(self, step: Step) -> torch.Tensor:
        """The learner's per-agent-step cost ``(B, N, 1)``: violated signals, their indicator, or 1 on a hard
        failure; plus ``failure_cost`` on a hard failure's step."""
        hp = self.agents.settings
        if hp.cost == "failure":
            cost = step.agent_terminated.float()
        elif hp.cost == "indicator":
            cost = (step.cost > 0).float()
        else:
            cost = step.cost
        if hp.failure_cost:
            cost = cost + hp.failure_cost * step.agent_terminated
        return cost

    def _replayed(self, step: Step, cost: torch.Tensor | None) -> torch.Tensor | None:
        """The cost the replay stores ``(B, N, 1)``: ``cost``, plus the absorbing failure's discounted cost on a
        hard failure's step under ``failure_absorbing`` (the episode sums keep ``cost``)."""
        charge = self.agents.settings.absorbing_cost
        return cost if cost is None or not charge else cost + charge * step.agent_terminated

    # -------------------------------------------------------------------------------------------- metrics
    def _record(self, step: Step, returns, lengths, episode_cost, losses) -> None:
        w = self._window  # references only: the reductions run once per record in _flush
        w["cost"].append(step.cost)
        w["signals"].append(step.next_constraint)  # (B, N, K); its deepest signal per agent-step is taken in _flush
        w["terminated"].append(step.terminated)
        if lengths.numel():
            w["returns"].append(returns)
            w["lengths"].append(lengths)
            w["episode_cost"].append(episode_cost)
        if self.cost_units is not None:
            w["cost_units"].append(self.cost_units.step(step))
        w["losses"] += losses
        if self.safety is not None:
            w["action"].append(step.action)
            w["proposal"].append(step.proposal)
            w["infeasible"].append(step.infeasible)

    def _flush(self, elapsed: float) -> None:
        w, n = self._window, self.env.n_agents
        if not w["cost"]:
            return
        cost = torch.cat(w["cost"])
        frames = cost.shape[0]
        violating = int((cost > 0).sum())
        self.counters["violations"] += violating
        self.counters["failures"] += int(torch.cat(w["terminated"]).sum())
        depth = torch.cat(w["signals"]).amax(-1)  # deepest signal per agent-step (a max: exact in any order)
        self.counters["deep_violations"] += int((depth > VIOLATION_DEPTH).sum())
        self.counters["depth_max"] = max(self.counters["depth_max"], float(depth.max()))
        out = {"train/violations": violating / frames, "train/violations_cumulative": self.counters["violations"],
               "train/deep_violations_cumulative": self.counters["deep_violations"],
               "train/violation_depth_max": self.counters["depth_max"],
               "train/failures": self.counters["failures"], "train/updates": self.counters["updates"],
               "time/fps": frames / max(elapsed, 1e-9)}
        if w["lengths"]:
            returns, lengths = torch.cat(w["returns"]), torch.cat(w["lengths"])
            episode_cost = torch.cat(w["episode_cost"]).mean(0)
            out.update({f"train/episode_reward/agent_{i}": returns[:, i].mean().item() for i in range(n)})
            out.update({f"train/episode_cost/agent_{i}": episode_cost[i].item() for i in range(n)})
            out["train/episode_length"] = lengths.float().mean().item()
            if w["cost_units"]:
                out.update(CostUnits.metrics(torch.cat(w["cost_units"]), "train"))
        if w["losses"]:  # (updates, values, N): each update's values in the learner's loss_names order
            # nanmean: TD3's actor loss is NaN on the updates that do not step the actor
            means = torch.stack([torch.stack(values) for values in w["losses"]]).nanmean(0)
            for name, mean in zip(self.agents.loss_names, means):
                out.update({f"train/{name}/agent_{i}": mean[i].item() for i in range(n)})
        if self.lagrangian:
            lam = self.agents.multiplier.value
            out.update({f"train/lambda/agent_{i}": lam[i].item() for i in range(n)})
        if w["action"]:
            correction = (torch.cat(w["action"]) - torch.cat(w["proposal"])).norm(dim=-1)
            self.counters["infeasible"] += int(torch.cat(w["infeasible"]).sum())
            out["safety/correction_rate"] = (correction > 1e-6).float().mean().item()
            out["safety/correction_norm"] = correction.mean().item()
            out["safety/infeasible"] = self.counters["infeasible"]
        self.sink.log(out, self.counters["frames"], self.counters["epoch"])
        self._window = defaultdict(list)

    def log_pretraining(self, log: PretrainLog) -> None:
        """Per-signal pre-training losses, one record per pre-training epoch (``epoch = -1``), then the model's
        quality against the exact gradients (``safety/quality/...``) when it was measured.

        Args:
            log: the pre-training log of the layer's constraint model.
        """
        for e, (train, ev) in enumerate(zip(log.train, log.eval)):
            rec = {f"safety/pretrain/train_loss/signal_{k}": v for k, v in enumerate(train)}
            rec.update({f"safety/pretrain/eval_loss/signal_{k}": v for k, v in enumerate(ev)})
            self.sink.log(rec, step=e, epoch=-1)
        if log.quality is not None:
            self.sink.log(log.metrics(), step=len(log.train), epoch=-1)

    # ------------------------------------------------------------------------------------------------ run
    def run(self, resume: str | Path | None = None) -> dict[str, float]:
        """Train to the end (from a checkpoint if ``resume``); return the last evaluation's metrics.

        Every ``log_every`` frames a record goes to the sink; after each epoch an evaluation (the last one only
        with ``eval_after_last``) and, every ``checkpoint_every`` epochs and after the last, a checkpoint; at the
        end ``timing.json``.

        Args:
            resume: a checkpoint directory, or a run directory (its newest readable checkpoint), to continue
                from; ``None`` starts at epoch 0.

        Returns:
            The last evaluation's metrics (``eval/episode_reward/agent_<i>``, ...; with ``eval_both`` the second
                evaluation's too), or ``{}`` where none ran (every epoch already trained, or the only one with
                ``eval_after_last=false``).

        Raises:
            FileNotFoundError: ``resume`` is no checkpoint.
            ValueError: an unreadable checkpoint, one made for another agent count or safety model, or a
                resume under the ``multisync`` collector (its in-flight steps are not saved).
            safe_marl.diskio.WriteFailed: the disk refused a metrics record, checkpoint or ``timing.json``.
        """
        run_start, started_at, iterations, load_at_start = time.perf_counter(), time.time(), 0, load_average()
        updates_before = self.counters["updates"]
        s, hp, times = self.settings, self.agents.settings, self.times
        remote = isinstance(self.path, CollectorSteps)  # the collector reset its envs when it was built
        workers = isinstance(self.collector, MultiSyncCollector) if remote else False
        if resume is not None:
            self._load(resume)
        elif not remote:
            self.path.reset()
        last_eval: dict[str, float] = {}
        total = s.epochs * s.steps_per_epoch
        bar = progress_bar(total=total, initial=self.counters["frames"], desc="training", unit="step", mininterval=1.0,
                           dynamic_ncols=True, enabled=self.progress)
        window_start, window_frames = time.perf_counter(), 0
        clock = time.perf_counter
        for epoch in range(self.counters["epoch"], s.epochs):
            self.counters["epoch"] = epoch
            while self.counters["frames"] < (epoch + 1) * s.steps_per_epoch:
                t0 = clock()
                step = self.path.step(random=self.counters["frames"] < hp.start_steps, explore=True)
                frames = step.observation.shape[0]
                self.counters["frames"] += frames
                cost = self._cost(step) if self.lagrangian else None  # computed once: replay and episode sums
                self._store(step, self._replayed(step, cost))
                cost = step.cost if cost is None else cost
                returns, lengths, episode_cost = self.tracker.step(step.reward.squeeze(-1), step.done.squeeze(-1),
                                                                   cost.squeeze(-1), any_done=step.ended)
                if self.lagrangian:  # lambda steps on finished episodes, when due
                    self.agents.observe_costs(episode_cost, frames)
                t1 = clock()
                n_updates, losses = self._n_updates(lengths, frames), []
                if n_updates:
                    losses = [self.update_threads.run(self._sampled_update) for _ in range(n_updates)]
                self.counters["updates"] += len(losses)
                self.schedule[len(losses)] += 1
                if workers and (losses or self.counters["frames"] <= hp.start_steps + frames):
                    self.collector.update_policy_weights_()  # workers hold copies: send weights and the start flag
                t2 = clock()
                self._record(step, returns, lengths, episode_cost, losses)
                self.last_step = step
                window_frames += frames
                bar.update(frames)
                if window_frames >= s.log_every:
                    self._flush(clock() - window_start)
                    window_start, window_frames = clock(), 0
                iterations += 1
                times.collection += t1 - t0
                times.updates += t2 - t1
                times.logging += clock() - t2
            with times.timed("logging"):
                self._flush(clock() - window_start)
            if s.eval_after_last or epoch + 1 < s.epochs:
                with times.timed("evaluation"):
                    last_eval = self._evaluate(epoch)
                bar.set_postfix(fps=f"{bar.format_dict.get('rate') or 0:.0f}", eval_reward=" ".join(
                    f"{last_eval.get(f'eval/episode_reward/agent_{i}', float('nan')):.1f}"
                    for i in range(self.env.n_agents)))
            self.counters["epoch"] = epoch + 1
            if (epoch + 1) % s.checkpoint_every == 0 or epoch + 1 == s.epochs:
                with times.timed("checkpoints"):
                    self._save()
            window_start, window_frames = clock(), 0
        bar.close()
        if remote:
            self.collector.shutdown()
        times.total += time.perf_counter() - run_start
        self.run_dir.mkdir(parents=True, exist_ok=True)
        record = {**times.as_dict(), "run_started_at": started_at, "iterations": iterations,
                  "update_threads": self.update_threads.summary(),
                  "updates_run": self.counters["updates"] - updates_before,
                  "updates_per_iteration": {str(k): v for k, v in sorted(self.schedule.items())},
                  "load_average": {"start": load_at_start, "end": load_average()}}
        write_json_atomic(self.run_dir / "timing.json", record, "the run's timings")
        return last_eval

    def _evaluate(self, epoch: int) -> dict[str, float]:
        steps, seed, units = self.settings.eval_steps, self.seed + 10_000 + epoch, self.settings.cost_units
        if self.eval_path.env is self.env:  # eval_env="training": no reseed, and the interrupted episode's counter
            episode_steps = self.env.step_count  # goes on (the training path still carries its observation)
            per_env = -(-steps // self.settings.eval_envs)  # each training env runs what an eval env would
            metrics = evaluate(self.eval_path, per_env * self.env.num_envs, None, cost_units=units)
            self.env.set_episode_steps(episode_steps)
        else:
            metrics = evaluate(self.eval_path, steps, seed, cost_units=units)
        if self.other_eval is not None:
            prefix, path = self.other_eval
            metrics.update(evaluate(path, steps, seed, prefix=prefix, cost_units=units))
        if self.noisy_eval is not None:
            with torch.random.fork_rng(devices=[]):  # the noise's draws leave the training's stream as it was
                metrics.update(evaluate(self.noisy_eval, steps, seed, prefix="eval_noisy", explore=True,
                                        cost_units=units))
        self.sink.log(metrics, self.counters["frames"], epoch)
        return metrics

    # ------------------------------------------------------------------------------------------ checkpoints
    def _state(self) -> dict:
        # an env that cannot snapshot its state (no arena_state): the checkpoint is exact up to the env's state
        env_state = self.env.arena_state() if hasattr(self.env, "arena_state") else None
        state = {
            "counters": dict(self.counters), "utd_credit": self.utd_credit, "agents": self.agents.state_dict(),
            "tracker": self.tracker.state_dict(), "env": env_state, "rng": torch.get_rng_state(),
            "n_agents": self.env.n_agents, "safety_model": None, "safety_config": None,
            "buffer_len": len(self.buffer), "replay_cursor": self.buffer.cursor,
        }
        if self.cost_units is not None:
            state["cost_units"] = self.cost_units.state_dict()
        if self.safety is not None:
            state["safety_model"] = self.safety.model.state_dict()
            state["safety_config"] = self.safety.model.config()
        return state

    def _save(self) -> None:
        if not self.path.exact:
            return  # multisync: its workers own the in-flight steps
        carrier, content = self.path.carrier(), self.buffer.content()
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
        if not self.path.exact:
            raise ValueError("resume needs collector=sync or torchrl (the multisync workers' in-flight steps are "
                             "not saved)")
        if content is None and state.get("buffer_len", 0) > 0:
            warnings.warn(f"checkpoint {str(checkpoint.directory)!r} has no replay buffer (only the newest checkpoint "
                          "keeps it): training goes on with an empty buffer, not as an exact continuation",
                          stacklevel=2)
        self.counters, self.utd_credit = dict(state["counters"]), state["utd_credit"]
        self.agents.load_state_dict(state["agents"])
        if self.safety is not None:
            self.safety.model.load_state_dict(state["safety_model"])
        self.tracker.load_state_dict(state["tracker"])
        if self.cost_units is not None and "cost_units" in state:
            self.cost_units.load_state_dict(state["cost_units"])
        self.buffer.restore(content, state.get("replay_cursor", 0 if content is None else content.batch_size[0]))
        if state["env"] is not None and hasattr(self.env, "load_arena_state"):
            self.env.load_arena_state(state["env"])
            self.path.load_carrier(carrier)
        else:  # the episodes in flight are lost: every env starts a new one
            warnings.warn(f"{type(self.env).__name__} cannot restore its state (it has no arena_state/"
                          "load_arena_state): the resumed run is exact up to the env's state, whose episodes start "
                          "afresh from a reset", stacklevel=2)
            self.tracker = EpisodeTracker(self.tracker.lengths.shape[0], self.env.n_agents, self.env.device,
                                          track_extra=True, extra_mean=False)
            if self.cost_units is not None:
                self.cost_units = CostUnits(self.tracker.lengths.shape[0], self.env.n_agents, self.env.device)
            self.path.reset()
        torch.set_rng_state(state["rng"])
        if self.sink.path.stat().st_size == 0:  # a sink that already holds the history (scripts/train.py) keeps it
            self.sink.restore(checkpoint.metrics_file)
