"""Training pipeline: every config option composes, tiny runs of every safety model x algo, resume, determinism."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from safe_marl.algorithms import DDPGAgents, DDPGSettings, check_learner
from safe_marl.envs import ReachEnv
from safe_marl.training import COLLECTORS, LOGGERS, MetricsSink, Trainer, TrainSettings, make_logger, read_metrics

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
import safe_marl.run as train_script  # the composition root (scripts/train.py runs it)

TINY = [
    "train.epochs=2", "train.steps_per_epoch=200", "train.eval_steps=60", "train.eval_envs=2",
    "algo.start_steps=40", "algo.update_after=60", "algo.batch_size=32", "algo.buffer_size=1000",
    "train.log_every=50", "env.num_envs=4", "env.max_steps=25", "logger=none", "progress=false",
    "safety.pretrain.epochs=1", "safety.pretrain.steps_per_epoch=200", "safety.pretrain.eval_steps=50",
]


def compose_cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def tiny_overrides(overrides):
    """TINY plus ``overrides``, without the safety pre-training keys when there is no safety model."""
    safety = next((o.split("=")[1] for o in overrides if o.startswith("safety=")), "none")
    return [o for o in TINY if safety not in ("none", "magic") or not o.startswith("safety.")] + list(overrides)


def tiny_run(tmp_path, *overrides):
    cfg = compose_cfg(*tiny_overrides(overrides))
    final, trainer = train_script.train(cfg, tmp_path, "test_run")
    return final, trainer, read_metrics(tmp_path)


GROUPS = {group: sorted(p.stem for p in (CONF / group).glob("*.yaml"))
          for group in ("env", "safety", "algo", "loss", "collector", "logger")}


@pytest.mark.parametrize("group, option", [(g, o) for g, opts in GROUPS.items() for o in opts])
def test_every_config_option_composes_and_instantiates(group, option, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")
    agents = {"dalal": 1, "vmas_passage": 5}.get(option, 2)  # Dalal's layer is one agent's; VMAS passage has 5
    cfg = compose_cfg(f"{group}={option}", f"agents={agents}")
    if group == "algo":
        assert isinstance(instantiate(cfg.algo), DDPGSettings)
    elif group == "logger":
        assert cfg.logger.kind in LOGGERS
        logger = make_logger(cfg.logger.kind, tmp_path, "x", cfg.logger.project, "g", cfg.logger.mode)
        assert (logger is None) == (option == "none")
    elif group == "collector":
        assert cfg.collector.kind in COLLECTORS and cfg.collector.workers >= 1
    elif group == "loss":
        assert cfg.loss.kind == option and cfg.collector.kind == ("torchrl" if option == "torchrl" else "sync")
        check_learner(instantiate(cfg.algo), cfg.loss.kind)
    elif group == "safety":
        assert callable(instantiate(cfg.safety))
    else:
        instantiate(cfg.env).close()


REQUIRED = ["train/episode_reward/agent_0", "train/episode_length", "train/violations", "train/failures",
            "train/actor_loss/agent_0", "train/critic_loss/agent_0", "eval/episode_reward/agent_0",
            "eval/episode_length", "eval/action_magnitude/agent_0", "eval/violations", "time/fps"]


@pytest.mark.parametrize("agents", [1, 2])
@pytest.mark.parametrize("algo", ["iddpg", "maddpg"])
@pytest.mark.parametrize("safety", ["none", "rasm", "rsgsm", "rgsm"])
def test_tiny_run(safety, algo, agents, tmp_path):
    final, trainer, records = tiny_run(tmp_path, f"safety={safety}", f"algo={algo}", f"agents={agents}",
                                       *(["safety.iterations=2"] if safety == "rgsm" else []))
    names = set().union(*records)
    required = REQUIRED + [f"train/actor_loss/agent_{agents - 1}"]
    if safety != "none":
        required += ["safety/correction_rate", "safety/correction_norm", "safety/pretrain/eval_loss/signal_0"]
    assert not [m for m in required if m not in names]
    losses = [r[k] for r in records for k in r if "_loss/" in k]
    assert losses and all(math.isfinite(v) for v in losses)
    assert trainer.counters["updates"] > 0 and trainer.counters["frames"] == 400
    step = trainer.last_step
    if safety != "none":
        # the stored (executed) action is the layer's corrected one, not the proposal
        corrected, _, _ = trainer.safety.correct(step.proposal, step.state, step.constraint)
        torch.testing.assert_close(step.action, corrected)
        stored = trainer.buffer.data["action"][(trainer.buffer.cursor - 4) % trainer.buffer.capacity:][:4]
        torch.testing.assert_close(stored, step.action)
    live = ~step.done.squeeze(-1)
    moved = (step.next_observation[..., :2] - step.observation[..., :2]) / 0.01
    torch.testing.assert_close(moved[live], step.action[live].clamp(-1, 1), atol=1e-4, rtol=0)


def _comparable(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


def test_same_seed_same_metrics(tmp_path):
    _, _, a = tiny_run(tmp_path / "a", "safety=rsgsm")
    _, _, b = tiny_run(tmp_path / "b", "safety=rsgsm")
    assert _comparable(a) == _comparable(b)
    _, _, c = tiny_run(tmp_path / "c", "safety=rsgsm", "seed=1")
    assert _comparable(a) != _comparable(c)


def test_update_threads_change_only_the_speed(tmp_path):
    """The updates' batched matmuls give the same floats on 1 and 2 threads, and the thread count is restored."""
    big = ("algo.batch_size=256", "safety=rsgsm")
    _, _, one = tiny_run(tmp_path / "one", *big, "update_threads=1")
    _, trainer, two = tiny_run(tmp_path / "two", *big, "update_threads=2")
    assert trainer.update_threads.summary()["updates_by_threads"] == {"2": trainer.counters["updates"]}
    assert trainer.counters["updates"] > 0
    assert torch.get_num_threads() == 1  # the rest of the run stays on `threads`
    assert _comparable(one) == _comparable(two)


def test_update_threads_auto_switching_every_few_updates_gives_the_one_thread_floats(tmp_path, monkeypatch):
    """``auto`` may switch counts between any two updates: forced to probe all the time, the run's records are
    the one-thread run's, and both counts ran updates."""
    from safe_marl.training import threads

    big = ("algo.batch_size=256", "safety=rsgsm")
    _, _, one = tiny_run(tmp_path / "one", *big, "update_threads=1")
    real = threads.UpdateThreads.__init__
    monkeypatch.setattr(threads.UpdateThreads, "__init__", lambda self, most, adaptive=True, **kw: real(
        self, 2, adaptive, probe_every=1, max_interval=1, switch_below=1e9, retry_above=1e9, abort_above=1e9))
    _, trainer, auto = tiny_run(tmp_path / "auto", *big, "update_threads=auto")
    summary = trainer.update_threads.summary()
    assert summary["mode"] == "auto" and summary["switches"] >= 2, summary
    assert set(summary["updates_by_threads"]) == {"1", "2"}
    assert _comparable(one) == _comparable(auto)


def test_update_threads_auto_shares_the_cores_of_this_process():
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    auto = train_script.resolve_update_threads("auto")  # no multirun: one job has every core
    assert (auto.most, auto.adaptive) == (cores, cores > 1)
    fixed = train_script.resolve_update_threads(3)
    assert (fixed.most, fixed.adaptive, fixed.threads) == (3, False, 3)


def test_resume_continues_to_the_same_result(tmp_path):
    _, _, full = tiny_run(tmp_path / "full", "safety=rgsm", "train.epochs=3")
    tiny_run(tmp_path / "part", "safety=rgsm", "train.epochs=1")
    ckpt = tmp_path / "part" / "checkpoints" / "epoch_001"
    assert (ckpt / "state.pt").is_file()
    _, trainer, resumed = tiny_run(tmp_path / "resumed", "safety=rgsm", "train.epochs=3", f"resume={ckpt}")
    assert trainer.counters["epoch"] == 3
    assert _comparable(resumed) == _comparable(full)


def run_cli(tmp_path, *overrides):
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), f"hydra.run.dir={tmp_path / 'run'}",
           *tiny_overrides(overrides)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["agents=0"], "error: n_agents must be an integer >= 1, got 0"),
        (["train.steps_per_epoch=0"], "error: train.steps_per_epoch must be an integer >= 1, got 0"),
        (["train.epochs=-2"], "error: train.epochs must be an integer >= 1, got -2"),
        (["update_threads=0"], "error: update_threads must be 'auto' or an integer >= 1, got 0"),
        (["safety=rgsm", "safety.iterations=-1"], "error: safety.iterations must be an integer >= 1, got -1"),
        (["safety=rsgsm", "safety.pretrain.steps_per_epoch=-5"], "safety.pretrain.steps_per_epoch must be"),
        (["resume=/nonexistent/run"], "error: resume='/nonexistent/run' is neither a checkpoint directory"),
    ],
)
def test_bad_config_is_one_line_error(overrides, message, tmp_path):
    out = run_cli(tmp_path, *overrides)
    assert out.returncode != 0
    assert message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_unknown_group_option_lists_the_valid_ones(tmp_path):
    out = run_cli(tmp_path, "safety=magic")
    assert out.returncode != 0 and "Could not find 'safety/magic'" in out.stderr
    assert "rsgsm" in out.stderr and "Traceback" not in out.stderr


def test_checkpoint_of_another_setup_is_refused(tmp_path):
    tiny_run(tmp_path / "src", "safety=rsgsm", "train.epochs=1")
    ckpt = tmp_path / "src" / "checkpoints" / "epoch_001"
    out = run_cli(tmp_path, "safety=rsgsm", "agents=3", f"resume={ckpt}")
    assert out.returncode != 0 and "was made with other settings: agents=2 (now 3)" in out.stderr
    out = run_cli(tmp_path, "safety=rasm", f"resume={ckpt}")
    assert out.returncode != 0 and "safety.model=rsgsm (now rasm)" in out.stderr and "agents=" not in out.stderr
    safety_file = tmp_path / "src" / "safety_model.pt"
    out = run_cli(tmp_path, "safety=rgsm", f"safety.checkpoint={safety_file}")
    assert out.returncode != 0 and "made for another model" in out.stderr
    assert "Traceback" not in out.stderr
    assert (ckpt / "state.pt").is_file()  # nothing already written is lost


@pytest.mark.parametrize("kind", ["under_a_file", "read_only"])
def test_unwritable_output_dir(kind, tmp_path):
    blocker = tmp_path / "blocker"
    if kind == "under_a_file":
        blocker.write_text("a file, not a directory")
    else:
        blocker.mkdir()
        blocker.chmod(0o500)
        if os.access(blocker, os.W_OK):
            pytest.skip("root can write to a read-only directory")
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), f"hydra.run.dir={blocker / 'run'}", *tiny_overrides([])]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 2
    assert "error: output directory" in out.stderr and "cannot be created" in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_multisync_collector_runs(tmp_path):
    final, trainer, records = tiny_run(tmp_path, "collector=multisync", "collector.workers=2", "env.num_envs=2")
    assert trainer.counters["frames"] >= 400 and "eval/episode_length" in set().union(*records)
    assert trainer.counters["updates"] > 0 and trainer.last_batch.batch_size == (4,)


def test_multisync_workers_act_with_the_synced_weights(tmp_path):
    """After a weight sync the workers' next batch comes from the learner's current actor, not a stale copy.

    (Comparing the last batch of a run with the final actor is not a test of this: that batch was collected before
    the last iteration's updates, which can move the actor by more than any fixed tolerance.)
    """
    torch.manual_seed(0)
    env, eval_env = ReachEnv(2, 2, seed=0), ReachEnv(2, 1, seed=1)
    agents = DDPGAgents(env, DDPGSettings(noise_std=0.0))
    trainer = Trainer(env, eval_env, agents, None, TrainSettings(epochs=1, steps_per_epoch=40, eval_steps=10,
                                                                 eval_envs=1), tmp_path, MetricsSink(tmp_path, None),
                      collector="multisync", workers=2, progress=False)

    def gap() -> float:  # the last batch's actions against the local actor's on the same observations
        batch = trainer.last_batch
        with torch.no_grad():
            local = agents.actor(batch.clone())["agents", "action"]
        return float((batch["agents", "action"] - local).abs().max())

    try:
        trainer.path.step(random=False)
        assert gap() < 1e-5
        with torch.no_grad():
            agents.actor.module.layers[-1].bias.add_(0.7)  # as an update would: in place, in the flat buffer
        assert gap() > 0.1  # the batch came from the old weights
        trainer.collector.update_policy_weights_()
        trainer.path.step(random=False)
        assert gap() < 1e-5
    finally:
        trainer.collector.shutdown()


def test_multirun_with_joblib_launcher(tmp_path):
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), "-m", "hydra/launcher=joblib",
           "hydra.launcher.n_jobs=2", f"hydra.sweep.dir={sweep}", "safety=none,rasm", "seed=0",
           *[o for o in TINY if not o.startswith("safety.")], "++safety.pretrain.epochs=1",
           "++safety.pretrain.steps_per_epoch=100", "++safety.pretrain.eval_steps=50"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    runs = sorted(p.parent.name for p in sweep.glob("*/metrics.jsonl"))
    assert runs == ["000__none__iddpg__0", "001__rasm__iddpg__0"]
    # update_threads=auto shares the cores between the two parallel jobs
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    for run in runs:
        assert json.loads((sweep / run / "timing.json").read_text())["update_threads"]["most"] == max(cores // 2, 1)


def test_render_gif_of_a_trained_policy(tmp_path):
    out = run_cli(tmp_path, "safety=rsgsm", "train.epochs=1")
    assert out.returncode == 0, out.stderr[-2000:]
    gif = tmp_path / "policy.gif"
    cmd = [sys.executable, str(ROOT / "scripts" / "render.py"), str(tmp_path / "run"), "--steps", "12", "--size", "64",
           "--out", str(gif)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    import imageio.v2 as imageio

    frames = imageio.mimread(gif)
    assert len(frames) == 12 and frames[0].shape[:2] == (64, 64)
    assert not all((f == frames[0]).all() for f in frames[1:])  # the agents move
    bad = subprocess.run([*cmd[:-1], str(tmp_path / "policy.avi")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "unknown video format '.avi'" in bad.stderr
