"""Environments as tasks: one config type per kind of env, and one protocol they all follow.

``EnvConfig`` is what a run's config holds: :class:`~dip_core.envs.treechop.env.TreeChopConfig` for TreeChop
and :class:`~dip_core.envs.woodpickaxe.env.WoodPickaxeConfig` for WoodPickaxe (Crafter worlds,
their own cache and settings) or :class:`~dip_core.envs.gym_env.GymEnvConfig` for any other
registered Gymnasium env (MiniGrid and BabyAI among them). Both offer the same
methods, which is all the trainer, evaluation and recording use:

``obs_shape``, ``train_seeds`` / ``heldout_seeds`` / ``seeds(split)``, ``procedural``,
``task()`` (the :class:`~dip_core.task.TaskSpec` record), ``make(split=, expert=)``,
``make_expert(env, noise=, rng=)``, ``prepare(progress=)``, ``demo_identity()`` and
``diverse()``.

A config's ``id`` picks its kind: TreeChop's id (or none, as in configs written before other envs
existed) gives a ``TreeChopConfig``, WoodPickaxe's a ``WoodPickaxeConfig``, any other id a
``GymEnvConfig``.
"""

from __future__ import annotations

import argparse
import json
from typing import Annotated, Any

from pydantic import Discriminator, Tag, TypeAdapter, ValidationError

from dip_core.envs.gym_env import GymEnvConfig
from dip_core.envs.treechop.env import CrafterConfig, TreeChopConfig
from dip_core.envs.woodpickaxe.env import WoodPickaxeConfig
from dip_core.registration import CRAFTER_IDS, TREECHOP_ID, WOODPICKAXE_ID
from dip_core.validation import describe


def _kind(value: Any) -> str:
    env_id = value.get("id", TREECHOP_ID) if isinstance(value, dict) else getattr(value, "id", None)
    if env_id == TREECHOP_ID:
        return "kind=treechop"
    return "kind=woodpickaxe" if env_id == WOODPICKAXE_ID else "kind=gym"


EnvConfig = Annotated[
    Annotated[TreeChopConfig, Tag("kind=treechop")]
    | Annotated[WoodPickaxeConfig, Tag("kind=woodpickaxe")]
    | Annotated[GymEnvConfig, Tag("kind=gym")],
    Discriminator(_kind),
]
"""A run's env: a Crafter task's own config (TreeChop, WoodPickaxe), or any Gymnasium env's."""


def env_data(env_id: str, kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``env`` entry of a run config for ``env_id`` made with ``kwargs`` (the Crafter tasks
    read them as their own settings, any other env passes them to ``gym.make``)."""
    if env_id in CRAFTER_IDS:
        return {"id": env_id, **(kwargs or {})}
    return {"id": env_id, "kwargs": kwargs or {}}


def env_config(env_id: str, kwargs: dict[str, Any] | None = None) -> CrafterConfig | GymEnvConfig:
    """The validated config of ``env_id`` made with ``kwargs``; errors name the field."""
    data = env_data(env_id, kwargs)
    try:
        return TypeAdapter(EnvConfig).validate_python(data)
    except ValidationError as exc:
        raise ValueError(describe(exc, "invalid env settings (--env-kwargs)", None)) from exc


def env_id_argument(text: str) -> str:
    """``--env ID``: an env id as given; an empty or blank one is refused (it would otherwise
    read as "not given" and pick TreeChop)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected an env id, e.g. {TREECHOP_ID} or MiniGrid-DoorKey-6x6-v0"
            " (leave --env out for TreeChop)"
        )
    if text != text.strip():
        raise argparse.ArgumentTypeError(
            f"{text!r}: the env id has spaces around it; did you mean {text.strip()!r}?"
        )
    return text


def add_env_arguments(parser: argparse.ArgumentParser) -> None:
    """``--env ID`` and ``--env-kwargs JSON`` (the same in every command that makes an env)."""
    parser.add_argument(
        "--env",
        type=env_id_argument,
        default=None,
        metavar="ID",
        help=f"Gymnasium env id, e.g. {WOODPICKAXE_ID} or MiniGrid-DoorKey-6x6-v0 (default"
        f" {TREECHOP_ID})",
    )
    parser.add_argument(
        "--env-kwargs",
        default=None,
        metavar="JSON",
        help="keyword arguments of the env, e.g. '{\"max_steps\": 100}' (TreeChop, WoodPickaxe:"
        ' their settings, e.g. \'{"worlds": "fixed"}\')',
    )


def parse_env_kwargs(raw: str | None) -> dict[str, Any]:
    """``--env-kwargs`` as a dict; a clear error for anything else."""
    if raw is None:
        return {}
    try:
        value = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--env-kwargs {raw!r}: not valid JSON ({exc})") from exc
    if not isinstance(value, dict):
        raise ValueError(f"--env-kwargs {raw!r}: expected a JSON object, e.g. '{{\"size\": 8}}'")
    return value


__all__ = [
    "CrafterConfig",
    "EnvConfig",
    "GymEnvConfig",
    "TreeChopConfig",
    "WoodPickaxeConfig",
    "add_env_arguments",
    "env_config",
    "env_data",
    "env_id_argument",
    "parse_env_kwargs",
]
