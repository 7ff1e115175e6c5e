"""Stop/Go policy checkpoints: ``NAME.msgpack`` (flax-serialised parameters) + ``NAME.json`` (config).

The JSON side holds the ``DQNConfig``, the ``ObsConfig``, the observation
size, the network hash it was trained on, the command and wall time, and the
training curve. Both files are written atomically (temp file + rename), the
parameters first, so a reader never sees a config without its parameters.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import serialization

from mtjax.files import write_bytes_atomic
from mtjax.intersection.dqn import DQNConfig, QNetwork
from mtjax.intersection.obs import ObsConfig, obs_dim

__all__ = ["CheckpointError", "Checkpoint", "save", "load"]


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not fit the observation being used."""


class Checkpoint(NamedTuple):
    params: dict
    dqn: DQNConfig
    obs: ObsConfig
    meta: dict  # everything else in the JSON (network sha256, command, curve, ...)


def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".msgpack", ".json") else p
    return stem.with_suffix(".msgpack"), stem.with_suffix(".json")


def save(path: str | Path, params, dqn: DQNConfig, obs: ObsConfig, meta: dict) -> Path:
    """Writes ``path.msgpack`` and ``path.json``; returns the JSON path."""
    p_params, p_json = _paths(path)
    write_bytes_atomic(p_params, serialization.to_bytes(jax.device_get(params)))
    doc = {"dqn": dataclasses.asdict(dqn), "obs": dataclasses.asdict(obs), "obs_dim": obs_dim(obs), **meta}
    write_bytes_atomic(p_json, (json.dumps(doc, indent=1) + "\n").encode())
    return p_json


def load(path: str | Path, *, expected_obs: ObsConfig | None = None) -> Checkpoint:
    """Reads a checkpoint written by ``save``.

    Raises:
      CheckpointError: a file is missing or malformed, or the checkpoint's
        observation size differs from ``expected_obs``'s.
    """
    p_params, p_json = _paths(path)
    for f in (p_params, p_json):
        if not f.exists():
            raise CheckpointError(f"checkpoint file {f} does not exist")
    try:
        doc = json.loads(p_json.read_text())
        dqn = DQNConfig(**{**doc["dqn"], "hidden": tuple(doc["dqn"]["hidden"])})
        obs = ObsConfig(**doc["obs"])
        size = int(doc["obs_dim"])
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{p_json}: not a Stop/Go checkpoint config ({exc})") from None
    if size != obs_dim(obs):
        raise CheckpointError(f"{p_json}: obs_dim {size} does not match its ObsConfig ({obs_dim(obs)})")
    if expected_obs is not None and obs_dim(expected_obs) != size:
        raise CheckpointError(
            f"{p_json}: observation size {size} does not match the controller's {obs_dim(expected_obs)}"
        )
    template = QNetwork(hidden=dqn.hidden).init(jax.random.PRNGKey(0), jnp.zeros((1, size), jnp.float32))
    try:
        params = serialization.from_bytes(template, p_params.read_bytes())
    except Exception as exc:  # msgpack / shape errors come in many types
        raise CheckpointError(f"{p_params}: parameters do not fit a {dqn.hidden} network of input {size} ({exc})") from None
    shapes_ok = jax.tree_util.tree_all(
        jax.tree_util.tree_map(lambda a, b: jnp.shape(a) == jnp.shape(b), template, params)
    )
    if not shapes_ok:
        raise CheckpointError(f"{p_params}: parameter shapes do not match a {dqn.hidden} network of input {size}")
    meta = {k: v for k, v in doc.items() if k not in ("dqn", "obs", "obs_dim")}
    return Checkpoint(params, dqn, obs, meta)
