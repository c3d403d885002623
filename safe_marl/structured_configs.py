"""The settings classes as Hydra structured configs: the one home of every default that conf/ composes.

Each schema is generated from its library class or function: the same fields, their types as OmegaConf holds
them (``Sequence[int]`` and ``tuple[float, float]`` become ``list``, ``str | os.PathLike`` ``str``) and the
library's defaults, so nothing is written twice. They are stored in the config group ``schema`` (never a choice on the command line);
``conf/<group>/*.yaml`` start from one (``defaults: [/schema/ddpg@_here_, _self_]``) and hold only the values a
preset changes:

============  =======================================================  ===================================
schema        library                                                  composed at
============  =======================================================  ===================================
``ddpg``      :class:`~safe_marl.algorithms.DDPGSettings`              ``algo`` (conf/algo/iddpg.yaml)
``td3``       :class:`~safe_marl.algorithms.TD3Settings`               ``algo`` (conf/algo/td3.yaml)
``train``     :class:`~safe_marl.training.TrainSettings`               ``train`` (conf/config.yaml)
``pretrain``  :class:`~safe_marl.safety.PretrainSettings`              ``safety.pretrain``
``safety``    :func:`~safe_marl.safety.build_safety_layer`'s keywords  ``safety`` (conf/safety_layer.yaml)
``reach``     :class:`~safe_marl.envs.ReachEnv`'s arguments            ``env`` (conf/env/reach.yaml)
============  =======================================================  ===================================

This is the only module of the package that knows Hydra's ConfigStore; the classes themselves never see a
``DictConfig``. Registered on import (:func:`register_configs`): every entry point that composes ``conf/``
imports it first (``scripts/train.py``, :mod:`safe_marl.cli`, :mod:`safe_marl.overrides`, the tests' conftest),
and a joblib or submitit worker receives the store with the task.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import sys
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hydra.core.config_store import ConfigStore

from safe_marl.algorithms import DDPGSettings, TD3Settings
from safe_marl.envs import ArenaParams, ReachEnv
from safe_marl.safety import PretrainSettings, build_safety_layer
from safe_marl.training import TrainSettings

GROUP = "schema"
REQUIRED = object()  # a setting with no config default: every preset sets it


@dataclass(frozen=True)
class Schema:
    """How one library object becomes a structured config.

    Args:
        name: the config's name in the ``schema`` group.
        at: where conf/ composes it (``algo``, ``safety.pretrain``).
        source: the settings dataclass, or the function or class whose keyword arguments are the settings.
        build: Hydra's build keys of the composed node (``_target_`` is derived from ``source``), e.g.
            ``{"_convert_": "all"}``; ``None``: no ``_target_`` either (the caller builds it, as ``train``).
        arguments: ``source``'s arguments that the caller passes at build time, not the config (``env``).
        required: arguments that have a library default but no config default: every preset must set them.
        extra: a dataclass whose fields ``source`` takes as ``**kwargs`` (ReachEnv's arena parameters).
    """

    name: str
    at: str
    source: Callable
    build: dict | None = None
    arguments: tuple[str, ...] = ()
    required: tuple[str, ...] = ()
    extra: type | None = None

    @property
    def node(self) -> str:
        """The schema dataclass's name, as it is pickled with a composed config."""
        return "".join(part[:1].upper() + part[1:] for part in self.source.__name__.split("_")) + "Schema"


SCHEMAS = (
    Schema("ddpg", "algo", DDPGSettings, build={"_convert_": "all"}),
    Schema("td3", "algo", TD3Settings, build={"_convert_": "all"}),
    Schema("train", "train", TrainSettings),
    Schema("pretrain", "safety.pretrain", PretrainSettings, build={}),
    # env and progress come from the training script when it builds the layer, never from conf/; every preset
    # names its model (conf/safety/<preset>.yaml), so the config has no default one
    Schema("safety", "safety", build_safety_layer, build={"_partial_": True, "_convert_": "all"},
           arguments=("env", "progress"), required=("model",)),
    Schema("reach", "env", ReachEnv, build={"_convert_": "all"}, extra=ArenaParams),
)


def public_path(obj) -> str:
    """``obj``'s import path through the shortest package that exports it (``safe_marl.algorithms.DDPGSettings``)."""
    parts = obj.__module__.split(".")
    for depth in range(1, len(parts) + 1):
        module = importlib.import_module(".".join(parts[:depth]))
        if getattr(module, obj.__qualname__, None) is obj:
            return f"{module.__name__}.{obj.__qualname__}"
    return f"{obj.__module__}.{obj.__qualname__}"


def omegaconf_type(hint) -> Any:
    """The type a schema field holds: a nested schema for a settings dataclass (the safety layer's ``pretrain``),
    else ``Any``.

    The schemas fix the keys and the defaults, not the types: OmegaConf's conversions would take values that the
    library refuses (``algo.centralised=yes`` as true, ``'5'`` as 5) and refuse others with messages that name no
    allowed values, so every value reaches the library's own checks as written (``safe_marl.validation``: one
    line that names the bad value and the allowed ones).
    """
    if dataclasses.is_dataclass(hint) and hint in _BY_SOURCE:
        return _BY_SOURCE[hint]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # PretrainSettings | None
        present = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(present) == 1 and dataclasses.is_dataclass(present[0]) and present[0] in _BY_SOURCE:
            return _BY_SOURCE[present[0]] | None
    return Any


def library_defaults(schema: Schema) -> dict[str, tuple[Any, Any]]:
    """``{name: (type hint, default)}`` of every setting ``schema.source`` takes, in its order; a setting with no
    library default (or a required one) has the default ``REQUIRED``."""
    if dataclasses.is_dataclass(schema.source):
        hints = typing.get_type_hints(schema.source)
        fields = {f.name: (hints[f.name], f.default if f.default is not dataclasses.MISSING else REQUIRED)
                  for f in dataclasses.fields(schema.source)}
    else:
        function = schema.source.__init__ if inspect.isclass(schema.source) else schema.source
        hints = typing.get_type_hints(function)
        fields = {name: (hints.get(name, Any), REQUIRED if p.default is inspect.Parameter.empty else p.default)
                  for name, p in inspect.signature(function).parameters.items()
                  if name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
    if schema.extra is not None:
        hints = typing.get_type_hints(schema.extra)
        fields.update({f.name: (hints[f.name], f.default) for f in dataclasses.fields(schema.extra)
                       if f.name not in fields})
    for name in schema.required:
        fields[name] = (fields[name][0], REQUIRED)
    return {name: value for name, value in fields.items() if name not in schema.arguments}


def config_default(value):
    """A library default as a config holds it: tuples as lists."""
    if isinstance(value, (tuple, list)):
        return [config_default(v) for v in value]
    return value


def make_schema(schema: Schema) -> type:
    """The structured-config dataclass of ``schema``: its build keys, then every setting with its default."""
    fields = []
    if schema.build is not None:
        fields.append(("_target_", str, dataclasses.field(default=public_path(schema.source))))
        fields += [(key, type(value), dataclasses.field(default=value)) for key, value in schema.build.items()]
    for name, (hint, default) in library_defaults(schema).items():
        if default is REQUIRED:
            fields.append((name, omegaconf_type(hint), dataclasses.field(default="???")))
        elif isinstance(default, (list, tuple)):  # a mutable default: a fresh list for every instance
            value = config_default(default)
            fields.append((name, omegaconf_type(hint), dataclasses.field(default_factory=lambda v=value: list(v))))
        else:
            fields.append((name, omegaconf_type(hint), dataclasses.field(default=default)))
    cls = dataclasses.make_dataclass(schema.node, fields)
    # pickled by reference with every composed config (joblib and submitit workers): importable from here
    cls.__module__, cls.__qualname__ = __name__, schema.node
    setattr(sys.modules[__name__], schema.node, cls)
    return cls


_BY_SOURCE: dict[Any, type] = {}
for _schema in SCHEMAS:  # in order: a schema may hold an earlier one (the safety layer holds pretrain's)
    _BY_SOURCE[_schema.source] = make_schema(_schema)


def register_configs() -> None:
    """Store every schema as ``schema/<name>`` in Hydra's ConfigStore (idempotent)."""
    store = ConfigStore.instance()
    for schema in SCHEMAS:
        store.store(group=GROUP, name=schema.name, node=_BY_SOURCE[schema.source])


register_configs()
