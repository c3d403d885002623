"""Every config composes and instantiates (that its defaults are the library's: tests/test_defaults_home.py)."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from safe_marl.envs import ReachEnv, check_safe_env

CONF = Path(__file__).resolve().parents[1] / "conf"


def compose_cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


# agent counts each env option is run with (VMAS passage has 5 agents; navigation needs a rival to be safe from)
ENV_AGENTS = {"reach": (1, 3), "vmas_navigation": (2, 3), "vmas_passage": (5,)}


def test_every_env_option_is_tested():
    assert sorted(ENV_AGENTS) == sorted(p.stem for p in (CONF / "env").glob("*.yaml"))


@pytest.mark.parametrize("option, agents", [(o, n) for o, counts in ENV_AGENTS.items() for n in counts])
def test_every_env_option_instantiates_and_meets_the_contract(option, agents):
    if option.startswith("vmas"):
        pytest.importorskip("vmas")
    cfg = compose_cfg(f"env={option}", f"agents={agents}")
    env = instantiate(cfg.env)
    assert env.n_agents == agents and check_safe_env(env).n_agents == agents
    if option == "reach":
        assert isinstance(env, ReachEnv)
    env.close()


# The config's defaults are the library's (and only presets differ): tests/test_defaults_home.py.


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


# Every DESIGN §6 row that protocol=code switches, as (config path, code value); the text value is the default.
CODE_ROWS = {
    "env.reward": "delta", "env.clip_actions": False, "env.safe_box": [0.05, 0.95], "env.spawn": "uniform",
    "env.respawn": "window", "env.reset_zero_step": True, "env.observe_velocity": False,
    "train.store_post_step_positions": True, "safety.pretrain.post_step_positions": True,
    "algo.init": "thesis_code", "safety.init": "thesis_code", "safety.inputs": "positions",
    "safety.pretrain.shuffle": False, "safety.pretrain.batch_unit": "agent_step",
    "safety.pretrain.optimiser": "per_signal", "algo.random_start": "direct", "algo.replay": "per_agent",
    "env.num_envs": 1, "train.eval_envs": 1, "train.eval_after_last": False,
}


def _get(cfg, path):
    node = cfg
    for part in path.split("."):
        node = node[part]
    return list(node) if hasattr(node, "__len__") and not isinstance(node, str) else node


def test_protocol_code_switches_every_row_and_text_keeps_the_defaults():
    code, text = compose_cfg("protocol=code", "safety=rsgsm"), compose_cfg("safety=rsgsm")
    assert compose_cfg("protocol=text", "safety=rsgsm") == text
    for path, value in CODE_ROWS.items():
        assert _get(code, path) == value, path
        assert _get(text, path) != value, path


def test_one_family_or_one_row_flips_back():
    flipped = compose_cfg("protocol=code", "protocol/geometry=text", "safety=rsgsm")
    assert flipped.env.spawn == "separated" and list(flipped.env.safe_box) == [0.1, 0.9]
    assert flipped.env.reward == "delta" and flipped.env.observe_velocity is False  # other families stay code
    assert compose_cfg("protocol=code", "env.reward=absolute").env.reward == "absolute"
    ablation = compose_cfg("protocol=code", "+ablation/to_text=reward")
    assert ablation.env.reward == "absolute" and ablation.env.clip_actions is False
    reverse = compose_cfg("+ablation/to_code=observation")
    assert reverse.env.observe_velocity is False and reverse.env.reward == "absolute"


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (CONF / "experiment").glob("*.yaml")))
def test_every_experiment_preset_composes(experiment):
    cfg = compose_cfg(f"+experiment={experiment}")
    assert cfg.study == experiment
    # the study's name is a plain value (unlike `experiment`, a config group): a preset's can be renamed
    assert compose_cfg(f"+experiment={experiment}", "study=renamed").study == "renamed"


def test_protocol_code_builds_every_part(tmp_path):

    import safe_marl.run as train_script  # the composition root (scripts/train.py runs it)
    plan = train_script.prepare(compose_cfg("protocol=code", "safety=rsgsm"), tmp_path / "run")
    assert plan.env.num_envs == 1 and not plan.env.params.clip_actions and plan.env.params.obs_dim == 6
    assert plan.algo.replay == "per_agent" and plan.settings.store_post_step_positions
    assert not (tmp_path / "run").exists()  # checking writes nothing


def test_import_safe_marl_is_enough_to_compose_conf_from_python(tmp_path):
    """The schemas conf/ starts from are registered by the package import itself (a fresh process)."""
    import subprocess
    import sys

    code = ("import safe_marl\nfrom hydra import compose, initialize_config_dir\n"
            f"with initialize_config_dir(config_dir={str(CONF)!r}, version_base='1.3'):\n"
            "    cfg = compose('config', overrides=['safety=rsgsm'])\nprint(cfg.safety.model, cfg.train.epochs)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 0 and out.stdout.split() == ["rsgsm", "10"], out.stderr[-2000:]
