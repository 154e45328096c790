"""Read demonstration files written by ``dynamem collect`` (see ``sim_eval/collect.py`` for the layout).

    from dynamem.sim_eval.demos import DemoReader
    with DemoReader("demos.h5") as r:
        print(r.env_name, r.env_kwargs, len(r))
        for demo in r:                       # complete demos only, in index order
            demo.obs["observation/image"]    # (T, H, W, 3) uint8
            demo.actions                     # (T, 7) float32
            demo.attrs["instruction"], demo.stage_steps

Which demos a file holds, and in which order, is :class:`dynamem.memory.cache.DemoFile`'s rule, shared with
the offline memory cache and the ``replay`` backbone: complete demos only (a demo being appended when a collect
was killed is invisible), ordered by the number in ``demo_<n>``; ``r[3]`` is the same demo to all three.
Needs h5py (the ``sim`` extra); no robosuite.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np
from dynamem.memory.cache import DemoFile

__all__ = ["Demo", "DemoReader", "read_demos"]


@dataclass(frozen=True)
class Demo:
    """One demonstration as arrays. ``obs`` keys are the observation keys (``observation/image``, ...)."""

    name: str
    obs: dict[str, np.ndarray]
    actions: np.ndarray  # (T, 7) float32
    states: np.ndarray  # (T, D) float64
    rewards: np.ndarray  # (T,) float32
    dones: np.ndarray  # (T,) uint8
    stage_flags: np.ndarray  # (T, K) bool
    stage: np.ndarray  # (T,) int16
    fail: np.ndarray  # (T,) bool
    attrs: dict[str, Any]

    @property
    def seed(self) -> int:
        return int(self.attrs["seed"])

    @property
    def instruction(self) -> str:
        return str(self.attrs["instruction"])

    @property
    def stage_names(self) -> tuple[str, ...]:
        return tuple(json.loads(self.attrs["stage_names"]))

    @property
    def stage_steps(self) -> tuple[int, ...]:
        """Stage boundaries: the step index at which each completed stage completed."""
        return tuple(int(s) for s in np.asarray(self.attrs["stage_steps"]).reshape(-1))

    def __len__(self) -> int:
        return len(self.actions)


def _attr(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


class DemoReader:
    """A demo file written by ``dynamem collect``, read as :class:`Demo` arrays (positions and names as
    :class:`~dynamem.memory.cache.DemoFile` lists them). ``obs_keys``: read only these observation keys."""

    def __init__(self, path: str | Path, obs_keys: list[str] | None = None):
        self._file = DemoFile(path)
        self.path = self._file.path
        self.obs_keys = obs_keys
        data = self._file.data
        env_args = self._file.env_args
        if env_args is None or "env_name" not in env_args:
            self._file.close()
            raise ValueError(f"{self.path}: data.attrs['env_args'] (JSON with env_name, env_kwargs) is missing; "
                             "demo files come from `dynamem collect`")
        self.env_name: str = env_args["env_name"]
        self.env_kwargs: dict[str, Any] = env_args.get("env_kwargs", {})
        self.failed_seeds = [int(s) for s in data.attrs.get("failed_seeds", [])]
        self.names: list[str] = self._file.names

    def __len__(self) -> int:
        return len(self.names)

    def length(self, i: int | str) -> int:
        """The number of steps of a demo, without reading its arrays."""
        return int(self._file.group(i)["actions"].shape[0])

    def __getitem__(self, i: int | str) -> Demo:
        name = self._file.name(i)
        g = self._file.data[name]
        obs: dict[str, np.ndarray] = {}

        def visit(path, node):
            if hasattr(node, "shape") and (self.obs_keys is None or path in self.obs_keys):
                obs[path] = node[()]

        g["obs"].visititems(visit)
        return Demo(
            name=name, obs=obs, actions=g["actions"][()], states=g["states"][()], rewards=g["rewards"][()],
            dones=g["dones"][()], stage_flags=g["stage_flags"][()], stage=g["stage"][()], fail=g["fail"][()],
            attrs={k: _attr(v) for k, v in g.attrs.items()},
        )

    def __iter__(self) -> Iterator[Demo]:
        for n in self.names:
            yield self[n]

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_demos(path: str | Path, obs_keys: list[str] | None = None) -> Iterator[Demo]:
    """Iterate the complete demos of ``path`` (opens and closes the file)."""
    with DemoReader(path, obs_keys) as r:
        yield from r
