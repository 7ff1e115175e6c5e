"""Stop/Go policy checkpoints: ``NAME.msgpack`` (flax-serialised parameters) + ``NAME.json`` (config).

The JSON side holds the ``DQNConfig``, the observation variant
(``paper``: ``obs.ObsConfig``, Wang et al.'s; ``v2``: ``obs_v2.V2Config``) and its config, the observation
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
from mtjax.intersection.obs_v2 import V2Config, v2_dim

__all__ = ["CheckpointError", "Checkpoint", "save", "load"]


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not fit the observation being used."""


class Checkpoint(NamedTuple):
    params: dict
    dqn: DQNConfig
    obs: ObsConfig | V2Config  # the observation variant is the config's type
    meta: dict  # everything else in the JSON (network sha256, command, curve, ...)

    @property
    def observation(self) -> str:
        return "v2" if isinstance(self.obs, V2Config) else "paper"


def _dim(obs: ObsConfig | V2Config) -> int:
    return v2_dim(obs) if isinstance(obs, V2Config) else obs_dim(obs)


def _typed(cls, fields: dict):
    """``cls(**fields)`` with each field of the type its default has (an int passes for a float); else ValueError."""
    if not isinstance(fields, dict):
        raise ValueError(f"{cls.__name__} must be an object, got {fields!r:.40}")
    defaults = cls()
    for name, value in fields.items():
        if not hasattr(defaults, name):
            continue  # cls(**fields) names it
        want = type(getattr(defaults, name))
        ok = (isinstance(value, bool) if want is bool
              else isinstance(value, (int, float)) and not isinstance(value, bool) if want is float
              else isinstance(value, int) and not isinstance(value, bool) if want is int
              else isinstance(value, want))  # fmt: skip
        if not ok:
            raise ValueError(f"{cls.__name__}.{name} must be {want.__name__}, got {value!r:.40}")
    return cls(**fields)


def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".msgpack", ".json") else p
    return stem.with_suffix(".msgpack"), stem.with_suffix(".json")


def save(path: str | Path, params, dqn: DQNConfig, obs: ObsConfig | V2Config, meta: dict) -> Path:
    """Writes ``path.msgpack`` and ``path.json``; returns the JSON path."""
    p_params, p_json = _paths(path)
    write_bytes_atomic(p_params, serialization.to_bytes(jax.device_get(params)))
    variant = "v2" if isinstance(obs, V2Config) else "paper"
    doc = {"dqn": dataclasses.asdict(dqn), "observation": variant, "obs": dataclasses.asdict(obs), "obs_dim": _dim(obs), **meta}
    write_bytes_atomic(p_json, (json.dumps(doc, indent=1) + "\n").encode())
    return p_json


def load(path: str | Path, *, expected_obs: ObsConfig | V2Config | None = None) -> Checkpoint:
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
        dqn = _typed(DQNConfig, {**doc["dqn"], "hidden": tuple(doc["dqn"]["hidden"])})
        if not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in dqn.hidden):  # () is linear
            raise ValueError(f"dqn.hidden must be positive layer sizes, got {list(dqn.hidden)}")
        variant = doc.get("observation", "paper")  # checkpoints from before v2 hold the paper's
        if variant not in ("paper", "v2"):
            raise ValueError(f"unknown observation variant {variant!r}")
        obs = _typed(V2Config if variant == "v2" else ObsConfig, doc["obs"])
        if any(v <= 0 for v in dataclasses.asdict(obs).values()):
            raise ValueError(f"observation caps must be positive, got {dataclasses.asdict(obs)}")
        size = int(doc["obs_dim"])
        own = _dim(obs)
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{p_json}: not a Stop/Go checkpoint config ({exc})") from None
    if size != own or own <= 0:
        raise CheckpointError(f"{p_json}: obs_dim {size} does not match its {type(obs).__name__} ({own})")
    if expected_obs is not None and (_dim(expected_obs) != size or type(expected_obs) is not type(obs)):
        raise CheckpointError(
            f"{p_json}: {variant} observation size {size} does not match the controller's {_dim(expected_obs)} "
            f"({type(expected_obs).__name__})"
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
    if not jax.tree_util.tree_all(jax.tree_util.tree_map(lambda a: bool(jnp.isfinite(a).all()), params)):
        raise CheckpointError(f"{p_params}: parameters hold NaN or inf (a diverged or damaged checkpoint)")
    meta = {k: v for k, v in doc.items() if k not in ("dqn", "obs", "obs_dim", "observation")}
    return Checkpoint(params, dqn, obs, meta)
