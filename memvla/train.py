"""Training memvla from scripted-expert demonstrations and the offline DynaMem cache (``dynamem train``).

Inputs: demo files as ``dynamem collect`` writes them, and for each the cache ``dynamem memory cache`` built from
it. Every training sample at step t pairs the observation of step t (image, state, prompt) with exactly the memory
the policy reads online at step t: the cached writes replayed through the bank's own read
(:func:`dynamem.memory.reads.episode_reads`, which checks the replay against the cached state byte for byte) and
turned into observation keys by the same function the served path's keys follow
(:func:`dynamem.memory.reads.latents_obs`). Targets: the next H actions (the last one repeated past the end);
the auxiliary labels (progress classes, past actions) come from :func:`dynamem.memory.reads.step_labels` and
:func:`dynamem.memory.reads.past_actions`.

Arms: ``memory`` (the bank as read online) and ``control`` (the same network, data and steps with memory zeroed
at every step: all-zero latents, all-False mask, as the middleware's zeroing switch gives).
Options that make memory necessary in the loss: ``history_dropout`` (probability a sample's memory is zeroed),
``slot_dropout`` (probability each valid slot is masked), ``upweight``/``upweight_key`` (sampling weight of steps a
demo marks in a (T,) bool dataset of that name, e.g. where a memoryless expert would act differently),
``aux_progress`` (progress-bin cross-entropy from the memory readout), ``aux_past`` (Past-Token Prediction: the
H previous actions from the memory readout).
``balance_tasks``: rescale the sampling weights so that every task (the demo files' env name) carries the same
total weight (:func:`task_balanced_weights`); by default a task is drawn in proportion to its steps, and a short
task among long ones (PickPlace's ~110 steps beside BinFill's ~400) gets few batches.

Outputs in ``out``: ``model.safetensors`` (the checkpoint the server loads), ``train_state.safetensors``
(optimizer, sampler RNG, step: resumable, written every ``checkpoint_every`` steps and at the end, atomically),
``loss.jsonl`` (one JSON object per logged step, with the process's resident size ``rss_mib``), ``loss.png``
(loss curves), ``run.json`` (the config).
Resuming with the same config continues bit for bit where the last checkpoint left off.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import ClassVar

import numpy as np

from dynamem.atomic import atomic_path, write_text

__all__ = ["DemoFrames", "TrainConfig", "TrainData", "load_training_data", "task_balanced_weights", "task_shares",
           "train"]


@dataclass(frozen=True)
class TrainConfig:
    demos: tuple[str, ...]
    caches: tuple[str, ...]
    out: str
    arm: str = "memory"
    steps: int = 2000
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 100
    seed: int = 0
    dim: int = 128
    chunk_len: int = 10
    history_dropout: float = 0.0
    slot_dropout: float = 0.0
    upweight: float = 1.0
    upweight_key: str = "memory_critical"
    aux_progress: float = 0.0
    aux_past: float = 0.0
    progress_bins: int = 10
    scene: bool = True
    image_size: int = 64
    mem_pool: int = 4
    trunk_blocks: int = 3
    prev_action: bool = True
    prev_action_dropout: float = 0.0   # P(a sample's observation/prev_action is zeroed) in training
    inject: str = "trunk"
    belief_teacher: float = 0.5
    head_scene: bool = False
    head_prev_action: bool = False     # the memory heads also read observation/prev_action (needs head_scene)
    gate_scale: float = 1.0
    aux_task: float = 0.0
    aux_stage: float = 0.0
    init_from: str = ""
    freeze_trunk: bool = False
    checkpoint_every: int = 500
    log_every: int = 10
    threads: int = 0
    progress: bool = True
    stream_frames: bool = False        # read each batch's frames from the demo files instead of holding them all
    frames_cache: str = ""             # a folder: the prepped frames memory-mapped from one file per demo file,
    #                                    shared by every process (dynamem.memvla.frames); overrides stream_frames
    balance_tasks: bool = False        # sample every task (demo file's env) with the same total weight
    action_head: str = "regression"    # or "flow": flow matching, integrated in flow_steps Euler steps
    flow_steps: int = 10

    def __post_init__(self):
        if self.arm not in ("memory", "control"):
            raise ValueError(f"arm must be 'memory' or 'control', got {self.arm!r}")
        if len(self.demos) != len(self.caches) or not self.demos:
            raise ValueError(f"give one cache per demo file: {len(self.demos)} demo file(s), "
                             f"{len(self.caches)} cache(s)")
        for name in ("history_dropout", "slot_dropout", "prev_action_dropout"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.prev_action_dropout > 0 and not self.prev_action:
            raise ValueError("prev_action_dropout needs the prev_action input (drop --no-prev-action)")
        from .model import INJECTIONS

        if self.inject not in INJECTIONS:
            raise ValueError(f"inject must be one of {INJECTIONS}, got {self.inject!r}")
        if not 0.0 <= self.belief_teacher <= 1.0:
            raise ValueError(f"belief_teacher must be in [0, 1], got {self.belief_teacher}")
        if self.inject in ("decision", "belief"):
            if self.aux_progress > 0 or self.aux_past > 0:
                raise ValueError(f"aux_progress and aux_past train heads on the trunk injection's readout, which "
                                 f"inject={self.inject!r} does not have; use aux_task/aux_stage")
            if self.aux_task <= 0 or self.aux_stage <= 0:
                raise ValueError(f"inject={self.inject!r} trains its memory heads on the labels alone: give "
                                 "aux_task > 0 and aux_stage > 0")
        elif self.head_scene or self.head_prev_action or self.gate_scale != 1.0:
            raise ValueError("head_scene, head_prev_action and gate_scale apply to inject='belief' only")
        if self.head_prev_action and not (self.head_scene and self.prev_action):
            raise ValueError("head_prev_action needs head_scene and the prev_action input (--head-scene, no "
                             "--no-prev-action)")
        if self.freeze_trunk and not self.init_from:
            raise ValueError("freeze_trunk keeps the trunk and action head of --init-from fixed; give --init-from")
        if self.inject == "decision" and self.arm == "control":
            raise ValueError("inject='decision' only changes how memory enters; train the control arm with the "
                             "default inject='trunk' (its memory is zeroed throughout)")
        from .model import ACTION_HEADS

        if self.action_head not in ACTION_HEADS:
            raise ValueError(f"action_head must be one of {ACTION_HEADS}, got {self.action_head!r}")
        if self.flow_steps < 1:
            raise ValueError(f"flow_steps must be >= 1, got {self.flow_steps}")
        if self.steps < 1 or self.batch_size < 1 or self.checkpoint_every < 1 or self.log_every < 1:
            raise ValueError("steps, batch_size, checkpoint_every and log_every must be >= 1")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["demos"], d["caches"] = list(self.demos), list(self.caches)
        return d

    def resume_key(self) -> dict:
        """What must match for a resume (everything but the run length, logging, display and where the frames are
        read from: streamed, mapped or held, the batches are the same bytes)."""
        d = self.to_dict()
        for k in ("steps", "progress", "log_every", "checkpoint_every", "threads", "stream_frames", "frames_cache"):
            d.pop(k)
        for k, default in LATER_FIELDS.items():   # added after runs were stored: left out at their default
            if d[k] == default:
                d.pop(k)
        return d


# TrainConfig fields added after training runs had stored their resume key: at these defaults they are left out
# of the key, so that those runs still resume (and a finished one is still recognised)
LATER_FIELDS = {"prev_action_dropout": 0.0, "head_prev_action": False, "balance_tasks": False,
                "action_head": "regression", "flow_steps": 10}


@dataclass
class Episode:
    name: str
    prompt: str
    frames: object            # (T, H, W, 3) uint8 array, a DemoFrames (streamed) or None once :func:`train` has
    #                           prepped them (its own data only)
    states: np.ndarray        # (T, Ds) float32
    actions: np.ndarray       # (T, A) float32
    stage_before: np.ndarray  # (T,) stages completed before the action of step t (StepLabels.stages_done)
    n_stages: int
    weight: np.ndarray        # (T,) float32
    reads: object             # dynamem.memory.reads.EpisodeReads
    variant: str = ""         # the demo's stage-name list (JSON): its hidden variable, e.g. which drawer
    task: str = ""            # the demo file's env name (e.g. "PickPlace"): the group of balance_tasks
    prev_actions: np.ndarray | None = None           # (T, A) float32 observation/prev_action
    scene_raw: dict = field(default_factory=dict)   # privileged/<key> -> (T, ...) as recorded
    scene: np.ndarray | None = None                  # (T, Dc) float32 (dynamem.memvla.scene.scene_matrix)
    pooled: object = None                            # (P, F) torch: each distinct bank entry pooled once
    prepped: object = None                           # (T, 3, h, w) torch: each frame through prep_image once
    source: tuple = ()                               # (demo file, demo name) the episode was read from


@dataclass
class TrainData:
    episodes: list[Episode]
    prompts: tuple[str, ...]
    slots: int
    multi: bool
    scene_keys: tuple = ()
    index: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))  # (N, 2) (episode, step)

    def __len__(self) -> int:
        return len(self.index)


class DemoFrames:
    """One demo's camera frames, read from its HDF5 file step by step (``frames[t]``, ``frames[a:b]``) instead of
    held in memory: the demo files store a frame per chunk, so a step is one chunk to inflate, and every process
    reading the same file shares the OS page cache of it (two arms side by side hold no frames of their own).
    The file is opened on first use, once per process (again if another handle of it closed it)."""

    _open: ClassVar[dict] = {}     # (pid, path) -> h5py.File

    def __init__(self, path: str | Path, key: str, length: int):
        self.path, self.key, self.length = str(path), key, int(length)
        self._ds = None      # the open dataset (this process's), resolved once: a path lookup per step costs more
        self._pid = -1

    def __len__(self) -> int:
        return self.length

    def _dataset(self):
        import h5py

        if self._ds is not None and self._pid == os.getpid() and self._ds.id.valid:
            return self._ds
        k = (os.getpid(), self.path)
        f = DemoFrames._open.get(k)
        if f is None or not f.id.valid:     # closing any handle of a file closes them all (h5py's strong close)
            # no chunk cache: steps are read at random, so it never hits, and the default one per open dataset
            # (8 MiB per open dataset here) grew each process of the five-task run by gigabytes over its 900 episodes
            f = DemoFrames._open[k] = h5py.File(self.path, "r", rdcc_nbytes=0)
        self._ds, self._pid = f[self.key], os.getpid()
        return self._ds

    def __getitem__(self, t):
        if isinstance(t, slice):
            return self._dataset()[t]
        t = int(t)
        if not 0 <= t < self.length:
            raise IndexError(f"{self.path}:{self.key}: step {t} of {self.length}")
        return self._dataset()[t]


def load_training_data(demo_paths, cache_paths, upweight_key: str = "memory_critical", upweight: float = 1.0,
                       scene: bool = True, layout=None, stream_frames: bool = False) -> TrainData:
    """Demos + caches -> per-episode arrays and memory reads. Refuses a cache that was not built from the demos.

    ``scene``: build the scene vector (:mod:`dynamem.memvla.scene`) from the demos' ``privileged/*`` keys (the
    union of the keys over all demos); demos without such keys give a model without a scene input. ``layout``: a
    trained network's scene layout (``net.cfg.scene_keys``) instead of the union, to score a checkpoint on demos
    of a subset of its tasks or on other demos. ``stream_frames``: each episode's ``frames`` is a
    :class:`DemoFrames` (read on demand; the images are not even inflated here) instead of an array."""
    import h5py
    from dynamem.memory.cache import config_from_cache, read_cache
    from dynamem.memory.reads import episode_reads, step_labels
    from dynamem.sim_eval.collect import expert_of_file
    from dynamem.sim_eval.demos import DemoReader

    from .scene import SCENE_PREFIX, scene_layout, scene_matrix

    episodes: list[Episode] = []
    slots, multi = None, None
    marked = 0
    experts: dict[str, tuple[str, dict]] = {}      # task -> (first file, its expert): one expert per task
    for dpath, cpath in zip(demo_paths, cache_paths):
        attrs, caches = read_cache(str(cpath))
        mem_cfg = config_from_cache(attrs)
        by_name = {c.name: c for c in caches}
        with DemoReader(dpath, _non_image_keys(dpath) if stream_frames else None) as reader, \
                h5py.File(dpath, "r") as raw:
            if not len(reader):
                raise ValueError(f"{dpath} has no complete demos")
            ex = expert_of_file(reader.env_name, raw["data"].attrs.get("expert"))
            first, seen = experts.setdefault(reader.env_name, (str(dpath), ex))
            if seen != ex:
                raise ValueError(f"{dpath} was labelled by {ex}, but {first} by {seen}: one task's demos and "
                                 f"DAgger rounds must come from one expert (collect or roll out again with one)")
            hidden = _hidden_variant_fn(reader.env_name)
            for demo in reader:
                cache = by_name.get(demo.name)
                if cache is None:
                    raise ValueError(f"{cpath} has no episode {demo.name!r} of {dpath}; build the cache from that "
                                     f"file: dynamem memory cache {dpath} -o {cpath}")
                states = np.asarray(demo.obs["observation/state"], np.float32)
                if len(cache.anchor) != len(demo) or not np.array_equal(cache.proprio, states):
                    raise ValueError(f"{cpath}:{demo.name} was built from another recording than {dpath}:"
                                     f"{demo.name} (lengths {len(cache.anchor)} vs {len(demo)} or different "
                                     "proprio); rebuild the cache")
                reads = episode_reads(cache, mem_cfg)
                if slots is None:
                    slots, multi = reads.slots, reads.multi
                elif (reads.slots, reads.multi) != (slots, multi):
                    raise ValueError(f"{cpath}: bank with {reads.slots} slots (multi={reads.multi}); earlier caches "
                                     f"have {slots} (multi={multi}); train on caches of one memory config")
                labels = step_labels(demo.stage, demo.stage_flags, max(1, len(demo.stage_names)))
                w = np.ones(len(demo), np.float32)
                g = raw["data"][demo.name]
                if upweight != 1.0 and upweight_key in g:
                    crit = np.asarray(g[upweight_key][()], bool).reshape(-1)
                    if crit.shape != (len(demo),):
                        raise ValueError(f"{dpath}:{demo.name}/{upweight_key} is {crit.shape}, need ({len(demo)},)")
                    w[crit] = float(upweight)
                    marked += 1
                raw_scene = {k: np.asarray(v) for k, v in demo.obs.items() if k.startswith(SCENE_PREFIX)} \
                    if scene else {}
                episodes.append(Episode(
                    name=f"{Path(dpath).name}:{demo.name}", prompt=demo.instruction, task=reader.env_name,
                    frames=DemoFrames(dpath, f"data/{demo.name}/obs/observation/image", len(demo)) if stream_frames
                    else np.asarray(demo.obs["observation/image"]), states=states,
                    actions=np.asarray(demo.actions, np.float32), stage_before=labels.stages_done,
                    n_stages=labels.n_stages, weight=w, reads=reads, scene_raw=raw_scene,
                    variant=json.dumps([demo.instruction, list(demo.stage_names),
                                        hidden({k: v[0] for k, v in demo.obs.items() if k.startswith("privileged/")})]),
                    prev_actions=_prev_actions(demo.obs, demo.actions), source=(str(dpath), demo.name)))
    if upweight != 1.0 and not marked:
        raise ValueError(f"--upweight {upweight} needs demos with a (T,) bool dataset {upweight_key!r}; none of "
                         f"{list(demo_paths)} has one")
    shapes: dict[str, tuple[int, ...]] = {}
    for e in episodes:
        for k, v in e.scene_raw.items():
            if shapes.setdefault(k, v.shape[1:]) != v.shape[1:]:
                raise ValueError(f"{e.name}: {k!r} is {v.shape[1:]} per step, other demos have {shapes[k]}")
    if layout is None:
        layout = scene_layout(shapes)
    else:
        layout = tuple((str(k), int(n)) for k, n in layout)
        known = dict(layout)
        for k, shp in shapes.items():
            if known.get(k) != int(np.prod(shp, dtype=np.int64)):
                raise ValueError(f"the demos' scene key {k!r} ({shp} per step) is not in the given layout "
                                 f"{[k for k, _ in layout]} with that size")
    for e in episodes:
        e.scene = scene_matrix(e.scene_raw, layout, len(e.actions), e.states) if layout else None
        e.scene_raw = {}
    prompts = tuple(sorted({e.prompt for e in episodes}))
    index = np.array([(i, t) for i, e in enumerate(episodes) for t in range(len(e.actions))], np.int64)
    return TrainData(episodes, prompts, int(slots), bool(multi), layout, index)


def _non_image_keys(path) -> list[str]:
    """The observation keys of a demo file but its camera images (every demo of a file has the same keys)."""
    import h5py

    keys: list[str] = []
    with h5py.File(path, "r") as f:
        groups = list(f["data"].values())
        if not groups or "observation/image" not in groups[0]["obs"]:
            raise ValueError(f"{path}: no observation/image to stream")
        groups[0]["obs"].visititems(lambda k, v: keys.append(k) if hasattr(v, "shape") and not (
            v.dtype == np.uint8 and len(v.shape) == 4) else None)
    return keys


def _hidden_variant_fn(env_name: str):
    """The task's :meth:`~dynamem.sim_eval.tasks.base.MemoryTask.hidden_variant` (a label the stage names do not
    carry, e.g. PutBackBlock's home mat); a constant for an unknown task name or where the tasks cannot load."""
    try:
        from dynamem.sim_eval.tasks import get_task_class

        return get_task_class(env_name).hidden_variant
    except (ImportError, ValueError):
        return lambda first_obs: 0


def _prev_actions(obs: dict, actions) -> np.ndarray:
    """The demo's ``observation/prev_action`` (T, A); demos recorded without it: the executed actions shifted by
    one (zeros at step 0), which is what the key holds."""
    if "observation/prev_action" in obs:
        return np.asarray(obs["observation/prev_action"], np.float32)
    a = np.asarray(actions, np.float32)
    return np.concatenate([np.zeros((1, a.shape[1]), np.float32), a[:-1]])


def _targets(ep: Episode, t: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    from dynamem.memory.reads import past_actions

    T = len(ep.actions)
    fut = ep.actions[np.minimum(np.arange(t, t + H), T - 1)]
    return fut, past_actions(ep.actions, t, H)


def sample_obs(ep: Episode, t: int, zeroed: bool) -> dict:
    """The observation of step t as the served policy sees it behind DynaMem (memory keys included).

    A model with a scene input gets the scene vector already built (key ``memvla/scene``, which
    :func:`dynamem.memvla.model.prepare_batch` takes in place of the ``privileged/*`` keys; the two agree:
    :func:`dynamem.memvla.scene.scene_matrix` row t equals :func:`~dynamem.memvla.scene.scene_vector`)."""
    o = {"observation/image": ep.frames[t], "observation/state": ep.states[t], "prompt": ep.prompt,
         "observation/prev_action": ep.prev_actions[t]}
    if ep.scene is not None:
        from .scene import SCENE_OBS_KEY

        o[SCENE_OBS_KEY] = ep.scene[t]
    o.update(ep.reads.obs_at(t, zeroed=zeroed))
    return o


def sample_inputs(ep: Episode, t: int, zeroed: bool) -> dict:
    """The training loop's sample: the same inputs as :func:`sample_obs` with each bank entry already pooled
    (``memory/pooled`` (S, F) gathered from the episode's pooled entries; zeros when ``zeroed``).

    The network's output on these inputs equals its output on :func:`sample_obs` (a test checks it bit for bit):
    pooling is a fixed op, done once per distinct entry instead of once per slot per sample."""
    import torch

    r = ep.reads
    v = int(r.version[t])
    o = {"observation/image": None if ep.frames is None or ep.prepped is not None else ep.frames[t],
         "image_prepped": None if ep.prepped is None else ep.prepped[t],
         "observation/state": ep.states[t], "prompt": ep.prompt, "scene": None if ep.scene is None else ep.scene[t],
         "observation/prev_action": ep.prev_actions[t]}
    if zeroed:
        o["memory/mask"] = np.zeros(r.slots, bool)
        o["memory/pooled"] = torch.zeros(r.slots, ep.pooled.shape[1])
        o["memory/times"] = np.zeros(r.slots, np.float32)
    else:
        o["memory/mask"] = r.mask[v]
        o["memory/pooled"] = ep.pooled[torch.from_numpy(r.index[v].astype(np.int64))]
        o["memory/times"] = r.times[v].astype(np.float32)
    return o


def collate(samples: list[dict], vocab: dict[str, int]):
    """:func:`sample_inputs` dicts -> the network's keyword arguments."""
    import torch

    if all(s.get("image_prepped") is not None for s in samples):
        kw = {"image": None, "image_prepped": torch.stack([s["image_prepped"] for s in samples])}
    else:
        kw = {"image": torch.from_numpy(np.stack([s["observation/image"] for s in samples]))}
    kw |= {"state": torch.from_numpy(np.stack([s["observation/state"] for s in samples]).astype(np.float32)),
          "prompt": torch.tensor([vocab[s["prompt"]] for s in samples], dtype=torch.int64),
          "prev_action": torch.from_numpy(np.stack([s["observation/prev_action"] for s in samples])),
          "mask": torch.from_numpy(np.stack([s["memory/mask"] for s in samples])),
          "times": torch.from_numpy(np.stack([s["memory/times"] for s in samples])),
          "pooled": torch.stack([s["memory/pooled"] for s in samples])}
    if samples[0]["scene"] is not None:
        kw["scene"] = torch.from_numpy(np.stack([s["scene"] for s in samples]))
    return kw


def drop_prev_action(prev, p: float, gen):
    """(B, A) previous actions -> the same with each row zeroed with probability ``p`` (the action at step 0 is
    zeros too, so a dropped row reads as "no previous action"): against a policy that copies its previous action,
    as in ChauffeurNet's past-motion dropout (Bansal et al. 2018). One draw per row from ``gen``."""
    import torch

    gone = torch.rand(prev.shape[0], generator=gen) < p
    return torch.where(gone[:, None], torch.zeros_like(prev), prev)


def _lr(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def _save_state(path: Path, opt, gen, step: int, cfg: TrainConfig) -> None:
    import safetensors.torch as st
    import torch

    sd = opt.state_dict()
    tensors = {"rng/torch": gen.get_state().clone()}
    scalars = {}
    for idx, s in sd["state"].items():
        for k, v in s.items():
            if torch.is_tensor(v):
                tensors[f"opt/{idx}/{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{idx}/{k}"] = v
    md = {"step": str(step), "param_groups": json.dumps(sd["param_groups"]), "scalars": json.dumps(scalars),
          "train_config": json.dumps(cfg.resume_key(), sort_keys=True)}
    with atomic_path(path) as tmp:
        st.save_file(tensors, str(tmp), metadata=md)


def _load_state(path: Path, opt, gen, cfg: TrainConfig) -> int:
    import safetensors.torch as st

    md = _state_metadata(path)
    if json.loads(md["train_config"]) != cfg.resume_key():
        raise ValueError(f"{path} was written by a run with another config; resume with the same options or "
                         "train into a new --out")
    tensors = st.load_file(str(path))
    gen.set_state(tensors.pop("rng/torch"))
    state: dict = {}
    for k, v in tensors.items():
        _, idx, name = k.split("/", 2)
        state.setdefault(int(idx), {})[name] = v
    for k, v in json.loads(md["scalars"]).items():
        idx, name = k.split("/", 1)
        state.setdefault(int(idx), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": json.loads(md["param_groups"])})
    return int(md["step"])


def _state_metadata(path: Path) -> dict:
    """The training state's metadata (step, optimiser groups, the config it was written with), no tensor read."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})


def _finished_run(out: Path, cfg: TrainConfig) -> dict | None:
    """The summary of a run in ``out`` that already reached ``cfg.steps`` with this config (read from its
    training state's metadata and ``run.json``, without loading a tensor), else None. A finished run with another
    config is left for :func:`_load_state` to refuse."""
    model_path, state_path, run_path = out / "model.safetensors", out / "train_state.safetensors", out / "run.json"
    if not (model_path.exists() and state_path.exists() and run_path.exists()):
        return None
    md = _state_metadata(state_path)
    if "step" not in md or json.loads(md.get("train_config", "null")) != cfg.resume_key():
        return None
    step = int(md["step"])
    if step < cfg.steps:
        return None
    run = json.loads(run_path.read_text())
    rows = [json.loads(x) for x in (out / "loss.jsonl").read_text().splitlines() if x.strip()] \
        if (out / "loss.jsonl").exists() else []
    return {"out": str(out), "model": str(model_path), "steps": cfg.steps, "resumed_from": step,
            "steps_done": step, "samples": run.get("samples"), "episodes": run.get("episodes"),
            "prompts": list(run.get("model", {}).get("prompts", [])), "final": rows[-1] if rows else {},
            "wall_s": 0.0}


def _row_tasks(data: TrainData) -> np.ndarray:
    """The task of each row of ``data.index`` (its episode's demo-file env name)."""
    names = np.array([e.task for e in data.episodes], dtype=str)
    return names[data.index[:, 0]] if len(data) else np.array([], str)


def task_shares(data: TrainData, weights: np.ndarray) -> dict[str, float]:
    """Each task's share of the sampling mass, ``weights`` being per row of ``data.index``."""
    tasks = _row_tasks(data)
    total = float(weights.sum())
    return {str(k): float(weights[tasks == k].sum()) / total for k in sorted(set(tasks.tolist()))} if total else {}


def task_balanced_weights(data: TrainData, weights: np.ndarray) -> np.ndarray:
    """``weights`` (per row of ``data.index``) rescaled task by task so that every task's total is the same; within
    a task the relative weights (e.g. ``upweight``'s) are kept."""
    tasks = _row_tasks(data)
    if (tasks == "").any():
        raise ValueError("balance_tasks needs every demo file to name its env (data.attrs['env_args'])")
    out = np.asarray(weights, np.float64).copy()
    names = sorted(set(tasks.tolist()))
    for k in names:
        sel = tasks == k
        out[sel] *= 1.0 / (len(names) * out[sel].sum())
    return out


def _write_jsonl(path: Path, rows: list[dict]) -> None:
    write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def plot_losses(jsonl: Path, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in ("loss", "action", "progress", "past"):
        pts = [(r["step"], r[key]) for r in rows if r.get(key) is not None]
        if pts:
            ax.plot(*zip(*pts), label=key)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title(f"memvla training ({jsonl.parent.name})")
    fig.tight_layout()
    try:
        with atomic_path(png) as tmp:
            fig.savefig(tmp, dpi=100)
    finally:
        plt.close(fig)


def train(cfg: TrainConfig, data: TrainData | None = None, log=print) -> dict:
    """Run (or resume) one training run; -> summary dict (steps, final loss, wall time, paths)."""
    import torch
    from dynamem.memory.reads import progress_bin
    from torch.nn import functional as F
    from tqdm import tqdm

    from .checkpoint import save_checkpoint
    from .model import MemVLAConfig, MemVLANet

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    done = _finished_run(out, cfg)
    if done is not None:        # a re-run of a finished run (e.g. a study resuming) loads no data
        log(f"{out} already finished {done['steps_done']} steps; nothing to do")
        log(json.dumps(done))
        return done
    owned = data is None      # the run loaded the data itself: nothing else reads its frames once they are prepped
    if data is None:
        data = load_training_data(cfg.demos, cfg.caches, cfg.upweight_key, cfg.upweight, cfg.scene,
                                  stream_frames=cfg.stream_frames or bool(cfg.frames_cache))
    ep0 = data.episodes[0]
    variants = sorted({e.variant for e in data.episodes})
    variant_id = {v: i for i, v in enumerate(variants)}
    n_stage_cls = max(e.n_stages for e in data.episodes) + 1
    dec = {"inject": cfg.inject, "task_classes": len(variants), "stage_classes": n_stage_cls,
           "task_variants": tuple(variants)} \
        if cfg.inject in ("decision", "belief") else {}
    mcfg = MemVLAConfig(prompts=data.prompts, state_dim=ep0.states.shape[1], action_dim=ep0.actions.shape[1],
                        chunk_len=cfg.chunk_len, dim=cfg.dim, max_slots=max(data.slots, 1),
                        entry_channels=int(ep0.reads.pool.shape[1]), entry_ndim=ep0.reads.pool.ndim - 1,
                        progress_bins=cfg.progress_bins,
                        scene_keys=tuple(data.scene_keys) if cfg.scene else (), image_size=cfg.image_size,
                        mem_pool=cfg.mem_pool, trunk_blocks=cfg.trunk_blocks, prev_action=cfg.prev_action,
                        action_head=cfg.action_head, flow_steps=cfg.flow_steps, **dec, **({"head_scene": cfg.head_scene, "gate_scale": cfg.gate_scale,
                                     "head_prev_action": cfg.head_prev_action}
                                  if cfg.inject == "belief" else {}))
    torch.manual_seed(cfg.seed)
    net = MemVLANet(mcfg)
    all_states = np.concatenate([e.states for e in data.episodes])
    all_actions = np.concatenate([e.actions for e in data.episodes])
    if cfg.frames_cache:
        _map_frames(data, net, cfg.frames_cache, owned, log)
    with torch.no_grad():
        net.state_mean.copy_(torch.from_numpy(all_states.mean(0)))
        net.state_std.copy_(torch.from_numpy(np.maximum(all_states.std(0), 1e-3)))
        net.action_mean.copy_(torch.from_numpy(all_actions.mean(0)))
        net.action_std.copy_(torch.from_numpy(np.maximum(all_actions.std(0), 1e-3)))
        if mcfg.scene_dim:
            all_scene = np.concatenate([e.scene for e in data.episodes])
            net.scene_mean.copy_(torch.from_numpy(all_scene.mean(0)))
            net.scene_std.copy_(torch.from_numpy(np.maximum(all_scene.std(0), 1e-3)))
        for e in data.episodes:   # each distinct bank entry pooled once (fixed op; see sample_inputs)
            if e.pooled is None or e.pooled.shape[1] != mcfg.entry_features:
                e.pooled = net.pool_entries(torch.from_numpy(np.asarray(e.reads.pool, np.float32)))
            if cfg.frames_cache:        # mapped above, by this call, for this network's image size
                continue
            if isinstance(e.frames, DemoFrames):     # streamed: each batch's frames are prepped as they are read
                e.prepped = None        # (not frames a call before this one mapped or prepped, at its size)
                continue
            e.prepped = torch.cat([net.prep_image(torch.from_numpy(e.frames[i:i + 256]))
                                   for i in range(0, len(e.frames), 256)])
            if owned:         # the loop reads only the prepped frames: holding both doubled the image memory
                e.frames = None
        entries = torch.cat([e.pooled for e in data.episodes if len(e.pooled)])
        if len(entries):
            net.entry_mean.copy_(entries.mean(0))
            net.entry_std.copy_(entries.std(0, unbiased=False).clamp(min=1e-3))
    if cfg.init_from:
        _init_from(net, cfg.init_from)
    if cfg.freeze_trunk:
        for name, prm in net.named_parameters():
            if name.split(".")[0] in TRUNK_PARAMS:
                prm.requires_grad_(False)
    vocab = {p: i for i, p in enumerate(mcfg.prompts)}
    trainable = [q for q in net.parameters() if q.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    weights = np.array([data.episodes[i].weight[t] for i, t in data.index], np.float64)
    shares = by_steps = task_shares(data, weights)
    if cfg.balance_tasks:
        weights = task_balanced_weights(data, weights)
        shares = task_shares(data, weights)
    log("task shares of the batches: " + ", ".join(f"{k} {v:.1%}" + (f" (by steps {by_steps[k]:.1%})"
                                                                    if cfg.balance_tasks else "")
                                                  for k, v in shares.items()))
    weights = torch.from_numpy(weights)
    model_path, state_path, log_path = out / "model.safetensors", out / "train_state.safetensors", out / "loss.jsonl"
    start = 0
    rows: list[dict] = []
    if state_path.exists() and model_path.exists():
        from .checkpoint import load_checkpoint

        net.load_state_dict(load_checkpoint(model_path).state_dict())
        start = _load_state(state_path, opt, gen, cfg)
        if log_path.exists():
            rows = [r for r in (json.loads(x) for x in log_path.read_text().splitlines() if x.strip())
                    if r["step"] < start and r["step"] % cfg.log_every == 0]     # drop a shorter run's last row
        log(f"resuming {out} at step {start}")
    write_text(out / "run.json", json.dumps({"train": cfg.to_dict(), "model": json.loads(mcfg.to_json()),
                                             "samples": len(data), "episodes": len(data.episodes),
                                             "task_shares": {k: round(v, 4) for k, v in shares.items()}},
                                            indent=1))
    meta = {"arm": cfg.arm, "train_config": json.dumps(cfg.to_dict(), sort_keys=True)}
    H = cfg.chunk_len
    net.train()
    last: dict = {}
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, disable=not cfg.progress,
               desc=f"memvla[{cfg.arm}]", unit="step")
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = _lr(cfg, step)
        pick = torch.multinomial(weights, cfg.batch_size, replacement=True, generator=gen).numpy()
        drop_all = (torch.rand(cfg.batch_size, generator=gen) < cfg.history_dropout).numpy()
        obs, fut, past, prog, var, stg = [], [], [], [], [], []
        for b, j in enumerate(pick):
            i, t = (int(x) for x in data.index[j])
            ep = data.episodes[i]
            obs.append(sample_inputs(ep, t, zeroed=cfg.arm == "control" or bool(drop_all[b])))
            f_, p_ = _targets(ep, t, H)
            fut.append(f_)
            past.append(p_)
            prog.append(progress_bin(int(ep.stage_before[t]), ep.n_stages, cfg.progress_bins))
            var.append(variant_id[ep.variant])
            stg.append(int(ep.stage_before[t]))
        kw = collate(obs, vocab)
        if cfg.prev_action_dropout > 0:   # the scene has to explain the action where the previous one is gone
            kw["prev_action"] = drop_prev_action(kw["prev_action"], cfg.prev_action_dropout, gen)
        if cfg.slot_dropout > 0:
            keep = torch.rand(kw["mask"].shape, generator=gen) >= cfg.slot_dropout
            kw["mask"] = kw["mask"] & keep
        if mcfg.inject == "belief":     # the trunk follows the labels (teacher) or the heads' own decision
            kw["belief"] = torch.cat([F.one_hot(torch.tensor(var), mcfg.task_classes),
                                      F.one_hot(torch.tensor(stg), mcfg.stage_classes)], -1).float()
            kw["belief_use"] = torch.rand(cfg.batch_size, generator=gen) < cfg.belief_teacher
        logging = step % cfg.log_every == 0 or step == cfg.steps - 1
        # The flow head integrates its chunk (no gradient, no draw from gen) only on the steps whose L1 is logged:
        # the weights are the same either way.
        o = net(**kw, integrate=logging or mcfg.action_head != "flow")
        a_mean, a_std = net.action_mean, net.action_std
        fut_n = (torch.from_numpy(np.stack(fut)) - a_mean) / a_std
        l_act = (o["actions_norm"] - fut_n).abs().mean() if "actions_norm" in o else None  # up-weighting: the sampler
        l_flow = None
        if mcfg.action_head == "flow":     # the integrated chunk's L1 is logged (no gradient); the velocity trains
            l_flow = net.flow_loss(o["features"], fut_n, gen)
            loss = l_flow
        else:
            assert l_act is not None
            loss = l_act
        valid = o["memory_valid"]
        l_prog = l_past = l_task = l_stage = None
        if cfg.aux_task > 0 and "task_logits" in o and bool(valid.any()):
            l_task = F.cross_entropy(o["task_logits"][valid], torch.tensor(var)[valid])
            loss = loss + cfg.aux_task * l_task
        if cfg.aux_stage > 0 and "stage_logits" in o and bool(valid.any()):
            l_stage = F.cross_entropy(o["stage_logits"][valid], torch.tensor(stg)[valid])
            loss = loss + cfg.aux_stage * l_stage
        if cfg.aux_progress > 0 and "progress_logits" in o and bool(valid.any()):
            l_prog = F.cross_entropy(o["progress_logits"][valid], torch.tensor(prog)[valid])
            loss = loss + cfg.aux_progress * l_prog
        if cfg.aux_past > 0 and "past" in o and bool(valid.any()):
            past_n = (torch.from_numpy(np.stack(past)) - a_mean) / a_std
            l_past = (o["past"][valid] - past_n[valid]).abs().mean()
            loss = loss + cfg.aux_past * l_past
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trainable, 1.0)
        opt.step()
        last = {"step": step, "loss": loss.item(), "action": None if l_act is None else l_act.item(),
                "progress": None if l_prog is None else l_prog.item(),
                "past": None if l_past is None else l_past.item(), "lr": opt.param_groups[0]["lr"],
                **({} if l_flow is None else {"flow": l_flow.item()}),
                "task": None if l_task is None else l_task.item(),
                "stage": None if l_stage is None else l_stage.item(),
                "gate": torch.tanh(mcfg.gate_scale * net.memory_gate().detach()).abs().mean().item(),
                "wall_s": time.perf_counter() - t0}
        if logging:
            last["rss_mib"] = _rss_mib()
            rows.append(last)
            bar.set_postfix(loss=f"{last['loss']:.4f}")
        if (step + 1) % cfg.checkpoint_every == 0 or step == cfg.steps - 1:
            net.eval()
            save_checkpoint(model_path, net, {**meta, "step": str(step + 1)})
            _save_state(state_path, opt, gen, step + 1, cfg)
            _write_jsonl(log_path, rows)
            net.train()
    bar.close()
    if not log_path.exists():
        _write_jsonl(log_path, rows)
    if rows:
        plot_losses(log_path, out / "loss.png")
    summary = {"out": str(out), "model": str(model_path), "steps": cfg.steps, "resumed_from": start,
               "samples": len(data), "episodes": len(data.episodes), "prompts": list(data.prompts),
               "final": last, "wall_s": round(time.perf_counter() - t0, 3)}
    log(json.dumps(summary))
    return summary


def _map_frames(data: TrainData, net, cache_dir: str, owned: bool, log) -> None:
    """Give every episode its prepped frames from the shared mapped file of its demo file (built once, by the
    first process to get there: :func:`dynamem.memvla.frames.map_prepped`)."""
    import torch

    from .frames import map_prepped

    by_file: dict[str, list[Episode]] = {}
    for e in data.episodes:
        if not e.source:
            raise ValueError(f"{e.name}: the episode does not say which demo file it came from; load it with "
                             "load_training_data")
        by_file.setdefault(e.source[0], []).append(e)
    for path, eps in by_file.items():
        views = map_prepped(path, [(e.source[1], len(e.actions)) for e in eps], net.prep_image, net.cfg.image_size,
                            cache_dir, log=log)
        for e in eps:
            e.prepped = torch.from_numpy(views[e.source[1]])
            if owned:
                e.frames = None


def _rss_mib() -> float | None:
    """This process's resident size now (MiB), for the loss log: the steady state of a long run, which a loader's
    peak does not show (the h5py chunk-cache growth of 2026-12-24 only showed after minutes of training)."""
    try:
        with open("/proc/self/statm") as f:
            return round(int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20, 1)
    except (OSError, ValueError, IndexError):
        return None


# the motor path: what ``freeze_trunk`` keeps at the ``init_from`` checkpoint's values
TRUNK_PARAMS = ("img", "state_in", "scene_in", "prev_in", "prompt_emb", "trunk_norm", "trunk", "head")


def _init_from(net, path: str) -> None:
    """Copy every tensor of checkpoint ``path`` whose name the network shares (the normalisation buffers
    included); refuses a checkpoint trained on other prompts, scene layout or sizes, naming what differs."""
    from .checkpoint import load_checkpoint

    src = load_checkpoint(path)
    a, b = src.cfg, net.cfg
    for name in ("prompts", "scene_keys", "state_dim", "action_dim", "chunk_len", "dim", "image_size",
                 "prev_action", "trunk_blocks", "action_head"):
        if getattr(a, name) != getattr(b, name):
            raise ValueError(f"--init-from {path}: its {name} is {getattr(a, name)!r}, this run's is "
                             f"{getattr(b, name)!r}; initialise from a checkpoint trained on the same data and sizes")
    own = net.state_dict()
    shared = {k: v for k, v in src.state_dict().items() if k in own and own[k].shape == v.shape}
    net.load_state_dict(shared, strict=False)


def config_fields() -> list[str]:
    return [f.name for f in fields(TrainConfig)]
