"""Fuzz the training command line: overrides drawn from the config schema, checked as the CLI checks them.

Hypothesis draws overrides of every setting of the composed config (values of the setting's own type and of
others, edge numbers, inf/nan, empty lists), config group choices (real and invented), unknown and added keys,
deletions and interpolations. Each case goes through the validation pass the CLI runs before it writes
anything, in process (:func:`safe_marl.overrides.compose_overrides`, then ``scripts/train.py``'s ``prepare``): it
either passes or fails with a one-line user error. About twenty of them, accepted and refused alike, then run
the real command on a tiny protocol: an accepted case trains (exit 0); a refused one exits 2 with one
``error:`` line, no traceback, and leaves no folder (or an existing one byte-identical). A case that passes
validation and then crashes fails the test.
"""

import hashlib
import importlib.util
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

from safe_marl.cli import USER_ERRORS, _root_cause
from safe_marl.overrides import compose_overrides

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
CASES = 500
# Every case starts from a tiny protocol (its own overrides come after and win), so that an accepted case
# can also run for real in seconds.
BASE = ["train.epochs=1", "train.steps_per_epoch=40", "train.eval_steps=50", "train.eval_envs=2",
        "algo.start_steps=20", "algo.update_after=30", "algo.batch_size=16", "algo.buffer_size=200",
        "env.num_envs=2", "env.max_steps=25", "safety.pretrain.epochs=1", "safety.pretrain.steps_per_epoch=100",
        "safety.pretrain.eval_steps=50", "safety.pretrain.num_envs=2", "safety.pretrain.quality_steps=0",
        "safety=rsgsm", "logger=none", "progress=false"]
# Settings whose larger values make a run (not its validation) long: an accepted case that draws one does not
# run for real.
COSTLY = {"train.epochs", "train.steps_per_epoch", "train.eval_steps", "train.eval_envs", "train.log_every",
          "env.num_envs", "env.max_steps", "agents", "env.n_agents", "algo.utd_ratio", "algo.updates_per_episode",
          "algo.batch_size", "algo.buffer_size", "algo.actor_hidden", "algo.critic_hidden", "algo.critic_obs_hidden",
          "algo.critic_act_hidden", "safety.iterations", "safety.hidden", "collector.workers", "collector",
          "safety.pretrain", "logger", "device", "experiment", "threads", "update_threads"}
# Sizes that the validation pass allocates (envs, the safety model): kept to values that fit in memory
ALLOCATED = {"agents", "env.n_agents", "env.num_envs", "train.eval_envs", "safety.hidden", "env.render_size"}


def _load_script(name):
    spec = importlib.util.spec_from_file_location(f"{name}_cli_fuzz_script", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


train_script = _load_script("train")


def _leaves(node: dict, prefix=""):
    """``(path, default)`` of every setting (not ``_target_`` and the like) of a composed config."""
    for key, value in node.items():
        if str(key).startswith("_"):
            continue
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _schema():
    return sorted(_leaves(OmegaConf.to_container(compose_overrides(["safety=rsgsm"], CONF))))


def _strings():
    """Every string value that a config file or a setting's default holds (most are some other setting's valid
    choice)."""
    found = set()

    def walk(value):
        if isinstance(value, dict):
            for v in value.values():
                walk(v)
        elif isinstance(value, list):
            for v in value:
                walk(v)
        elif isinstance(value, str) and "$" not in value and "." not in value and "/" not in value:
            found.add(value)

    for path in CONF.rglob("*.yaml"):
        walk(yaml.safe_load(path.read_text()))
    walk([default for _, default in SCHEMA])  # the library's defaults, which conf/ no longer restates
    return sorted(found)


SCHEMA = _schema()
STRINGS = _strings()
GROUPS = sorted({str(p.parent.relative_to(CONF)) for p in CONF.rglob("*.yaml") if p.parent != CONF})
OPTIONS = {g: sorted(p.stem for p in (CONF / g).glob("*.yaml")) for g in GROUPS}
ADDED_GROUPS = ("experiment", "ablation/to_text", "ablation/to_code")  # groups the default config does not choose


def literal(value) -> str:
    """``value`` in Hydra's override grammar."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value == math.inf else "-inf" if value == -math.inf
                                                 else repr(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return "'" + value + "'"
    return "[" + ",".join(literal(v) for v in value) + "]"


idents = st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=8).map(lambda s: "z" + s)
small_ints = st.sampled_from([-1, 0, 1, 2, 3, 5, 8, 17, 64, 300, 1000])
huge_ints = st.sampled_from([2**31, 2**63, 2**64, -(2**63) - 1, 10**30])
floats = st.one_of(st.sampled_from([0.0, -0.0, -1.0, 1e-12, 0.01, 0.5, 0.99, 1.0, 2.0, 1e30, math.inf, -math.inf,
                                    math.nan]), st.floats(0, 1))
strings = st.one_of(st.sampled_from(STRINGS), idents, st.sampled_from(["", "x y", "True", "1"]))
scalars = st.one_of(st.none(), st.booleans(), small_ints, floats, strings)
lists = st.lists(st.one_of(small_ints, floats, st.booleans()), max_size=3)


def values_for(key: str, default):
    """Values of the setting's own type (most draws) and of any other."""
    ints = small_ints if key in ALLOCATED else st.one_of(small_ints, huge_ints)
    if isinstance(default, bool):
        own = st.one_of(st.booleans(), st.sampled_from([0, 1, "yes"]))
    elif isinstance(default, int):
        own = st.one_of(ints, floats)
    elif isinstance(default, float):
        own = st.one_of(floats, ints)
    elif isinstance(default, list):
        own = st.lists(st.one_of(small_ints, floats), max_size=3) if key in ALLOCATED else lists
    elif isinstance(default, str) and default.startswith("${"):  # env.seed: ${seed}
        own = st.one_of(ints, st.just(default))
    else:  # strings and null defaults (utd_ratio, label, checkpoint ...)
        own = st.one_of(strings, st.none(), floats)
    return st.one_of(own, own, own, scalars, lists if key not in ALLOCATED else st.just([]))


@st.composite
def setting_override(draw):
    key, default = draw(st.sampled_from(SCHEMA))
    value = draw(values_for(key, default))
    if key == "env.render_mode" and value == "human":  # the PyBullet GUI: no display here
        value = None
    if key == "resume" and value is not None:
        value = draw(st.sampled_from(["/nonexistent/run", str(ROOT / "conf")]))
    return key, f"{key}={literal(value)}"


@st.composite
def group_override(draw):
    group = draw(st.sampled_from(GROUPS))
    choice = draw(st.one_of(st.sampled_from(OPTIONS[group]), idents))
    prefix = "+" if group in ADDED_GROUPS else ""
    return group.split("/")[0], f"{prefix}{group}={choice}"


@st.composite
def odd_override(draw):
    """Unknown keys and groups, added and deleted settings, interpolations."""
    key, _ = draw(st.sampled_from(SCHEMA))
    parent = key.rpartition(".")[0]
    name = draw(idents)
    unknown = f"{parent}.{name}" if parent else name
    return key, draw(st.sampled_from([
        f"{unknown}=1", f"+{unknown}=1", f"++{unknown}=2", f"~{key}", f"+{key}=1", f"++{key}=1",
        f"{name}/{name}=x", f"{name}=x", f"{key}=${{seed}}", f"{key}=${{{name}}}", f"{key}=[1", f"{key}={{a:1}}",
    ]))


overrides = st.lists(st.one_of(setting_override(), setting_override(), group_override(), odd_override()),
                     min_size=1, max_size=3)


def validate(case: list[str], run_dir: Path) -> str | None:
    """What the CLI's validation pass says of ``case``: ``None`` (accepted) or its one-line error.

    Any error that is not a user error (or a user error of several lines) is raised: it would be a traceback.
    """
    try:
        cfg = compose_overrides(BASE + case, CONF)
        train_script.prepare(cfg, run_dir)
    except Exception as exc:  # sorted below, as the CLI sorts it
        cause = _root_cause(exc)
        if not isinstance(cause, USER_ERRORS):
            raise
        message = str(cause.args[0] if isinstance(cause, KeyError) and cause.args else cause)
        assert message and "\n" not in message, f"{case}: a user error of several lines: {message!r}"
        return message
    return None


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    """Every case drawn, as ``(overrides, touched keys, error or None)``."""
    run_dir = tmp_path_factory.mktemp("fuzz") / "run"
    seen: list[tuple[list[str], set[str], str | None]] = []

    @settings(max_examples=CASES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(overrides)
    def check(drawn):
        case = [text for _, text in drawn]
        error = validate(case, run_dir)
        assert not run_dir.exists(), f"{case}: the validation pass wrote {run_dir}"
        seen.append((case, {key for key, _ in drawn}, error))

    check()
    return seen


def test_every_case_passes_or_is_refused_in_one_line(fuzzed):
    assert len(fuzzed) >= CASES
    refused = [error for _, _, error in fuzzed if error is not None]
    # the draws reach both outcomes, and many different refusals
    assert 0.05 * len(fuzzed) < len(refused) < 0.95 * len(fuzzed)
    assert len({error.split(",")[0][:40] for error in refused}) > 30


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


def _costly(keys: set[str]) -> bool:
    return any(key == c or key.startswith(f"{c}.") for key in keys for c in COSTLY)


def _run(case: list[str], run_dir: Path, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline"}
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *BASE, *case,
                           f"hydra.run.dir={run_dir}"], capture_output=True, text=True, timeout=600, cwd=cwd,
                          env=env, check=False)


def test_the_real_command_agrees(fuzzed, tmp_path):
    """Ten accepted cases train; ten refused ones exit 2 in one line and leave the folder as it was."""
    accepted = [case for case, keys, error in fuzzed if error is None and not _costly(keys)]
    refused, kinds = [], set()
    for case, _, error in fuzzed:  # one case per kind of refusal, so the ten differ
        kind = error.split(" ")[0:2] if error is not None else None
        if kind is not None and str(kind) not in kinds:
            kinds.add(str(kind))
            refused.append((case, error))
    assert len(accepted) >= 10 and len(refused) >= 10
    picked_accepted = accepted[:: max(len(accepted) // 10, 1)][:10]
    picked_refused = refused[:: max(len(refused) // 10, 1)][:10]

    existing = None
    for i, case in enumerate(picked_accepted):
        run_dir = tmp_path / f"accepted_{i}"
        out = _run(case, run_dir, tmp_path)
        assert out.returncode == 0, f"{case} passed validation, then failed:\n{out.stderr[-3000:]}"
        assert (run_dir / "run.json").is_file()
        existing = existing or run_dir
    before = _digest(existing)
    for i, (case, error) in enumerate(picked_refused):
        run_dir = existing if i % 2 else tmp_path / f"refused_{i}"
        out = _run(case, run_dir, tmp_path)
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2, f"{case}: exit {out.returncode}, expected 2 ({error}):\n{out.stderr[-3000:]}"
        assert "Traceback" not in out.stderr, out.stderr[-3000:]
        assert [line for line in lines if line.startswith("error: ")] == [lines[-1]], out.stderr[-3000:]
        assert all(line.startswith(("error: ", "warning: ")) for line in lines), out.stderr[-3000:]
        if run_dir == existing:
            assert _digest(existing) == before, f"{case} changed the existing run folder"
        else:
            assert not run_dir.exists(), f"{case} left {run_dir}"
