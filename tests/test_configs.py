"""Every config composes and instantiates; config defaults equal the library defaults."""

import dataclasses
import inspect
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from safe_marl.envs import ArenaParams, ReachEnv

CONF = Path(__file__).resolve().parents[1] / "conf"


def compose_cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize("option", sorted(p.stem for p in (CONF / "env").glob("*.yaml")))
@pytest.mark.parametrize("agents", [1, 3])
def test_every_env_option_instantiates(option, agents):
    cfg = compose_cfg(f"env={option}", f"agents={agents}")
    env = instantiate(cfg.env)
    assert isinstance(env, ReachEnv) and env.n_agents == agents
    env.close()


# Deliberate differences: training batches 20 envs by default, the library's constructor makes one.
CONFIG_DEFAULTS = {"num_envs": 20}


def test_reach_yaml_defaults_match_the_library():
    cfg = compose_cfg()
    # ReachEnv's own arguments, then the arena's, whose defaults live in ArenaParams (ReachEnv takes them as **arena)
    defaults = {n: p.default for n, p in inspect.signature(ReachEnv.__init__).parameters.items() if n != "arena"}
    defaults.update({f.name: f.default for f in dataclasses.fields(ArenaParams) if f.name != "n_agents"})
    assert set(defaults) - {"self"} <= set(cfg.env), "every env parameter has a line in conf/env/reach.yaml"
    for name, value in cfg.env.items():
        if name.startswith("_") or name in ("n_agents", "seed"):
            continue
        if name in CONFIG_DEFAULTS:
            assert value == CONFIG_DEFAULTS[name], name
            continue
        default = defaults[name]
        default = list(default) if isinstance(default, tuple) else default
        assert value == default, name


SAFETY = sorted(p.stem for p in (CONF / "safety").glob("*.yaml"))
PRETRAIN = sorted(p.stem for p in (CONF / "safety" / "pretrain").glob("*.yaml"))


@pytest.mark.parametrize("safety", SAFETY)
@pytest.mark.parametrize("pretrain", PRETRAIN)
def test_every_safety_preset_takes_every_pretrain_schedule(safety, pretrain):
    from safe_marl.safety import PretrainSettings

    cfg = compose_cfg(f"safety={safety}", f"safety/pretrain={pretrain}", "safety.pretrain.lr=0.003", "seed=4")
    settings = instantiate(cfg.safety.pretrain)
    assert isinstance(settings, PretrainSettings) and settings.lr == 0.003 and settings.seed == 4
    assert (settings.num_envs == 1) == (pretrain == "code")


def test_pretrain_default_matches_the_library():
    from safe_marl.safety import PretrainSettings

    settings = instantiate(compose_cfg("safety=rsgsm").safety.pretrain)
    assert settings == PretrainSettings()


def test_bad_pretrain_values_fail_in_one_line():
    for override, match in (("safety.pretrain.lr=inf", "lr must be a finite number > 0, got inf"),
                            ("safety.hidden=[0]", "positive integers, got [0]"),
                            ("safety.hidden=[-4]", "positive integers, got [-4]")):
        cfg = compose_cfg("safety=rsgsm", override)
        with pytest.raises(Exception) as info:
            instantiate(cfg.safety)(ReachEnv(n_agents=2), progress=False)
        assert match in str(info.value)


def test_dalal_names_its_progress_bar():
    assert compose_cfg("safety=dalal", "agents=1").safety.label == "dalal"
    assert compose_cfg("safety=rasm").safety.label is None
