"""GPU device check: in-process π0.5 vs the same checkpoint behind openpi's server, on the same observations.

What it compares (on a machine with CUDA, the weights and both stacks):

- **in-process**: LeRobot's ``PI05Policy.from_pretrained(--weights)`` on CUDA, fed our observation (two 224x224
  RGB cameras, the 8-D state, the prompt) through the checkpoint's own pre/post-processors
  (``make_pre_post_processors``): ``predict_action_chunk`` under a fixed torch seed. This is the call the
  in-process ``pi05`` adapter wraps; that adapter is not in this repository yet because LeRobot 0.4.4 cannot be
  installed beside our torch 2.13 (docs/adapters.md, "Not here"), so the script calls LeRobot itself;
- **openpi-remote**: our ``openpi-remote`` adapter (``make_backbone("openpi-remote", url=--openpi-url)``: the
  observation map, our msgpack_numpy codec, the per-episode connection) against an openpi
  ``WebsocketPolicyServer`` serving the same checkpoint (e.g. ``scripts/serve_policy.py policy:checkpoint
  --policy.config=pi05_libero``);
- on ``--n`` seeded observations, the two chunks (the first ``min(H)`` rows, the first ``min(D)`` dims):
  ``max_abs_diff`` and ``mean_abs_diff``. openpi's wire carries no noise, so the two sample their own: the
  yardstick is the in-process policy against itself under two seeds (``self_max_abs_diff``); the check passes
  when the remote difference is within ``--slack`` times that yardstick (plus ``--atol``). Exit 0: passed; 1:
  failed (the JSON says where); 0 with ``"compared": false``: nothing to compare on this machine.

Without CUDA, weights, LeRobot or an openpi server it compares nothing and says so in one line on stderr
(``gpu_check: no CUDA / no weights: nothing compared (...)``) and in the JSON on stdout, exit 0.

Usage: ``python bench/gpu_check.py --weights DIR_OR_HUB_ID --openpi-url ws://127.0.0.1:8000 [--n 8]``
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
from typing import Any

import numpy as np

WOULD_COMPARE = [
    "in-process: LeRobot PI05Policy (--weights) on CUDA, predict_action_chunk via the checkpoint's processors",
    "openpi-remote: our openpi-remote adapter -> openpi WebsocketPolicyServer (--openpi-url), same checkpoint",
    ("per observation: max/mean |in-process - remote| over the common rows and dims, against the in-process "
     "policy's own two-seed difference as the yardstick"),
]


def missing_prerequisites(weights: str | None, openpi_url: str | None) -> list[str]:
    """What this machine lacks for the comparison (empty: everything is there)."""
    missing = []
    if importlib.util.find_spec("torch") is None:
        missing.append("no CUDA (torch is not installed)")
    else:
        import torch

        if not torch.cuda.is_available():
            missing.append(f"no CUDA (torch {torch.__version__}: torch.cuda.is_available() is False)")
    if not weights:
        missing.append("no weights (--weights not given: a LeRobot pi05 checkpoint directory or hub id)")
    elif not os.path.isdir(weights) and not _is_hub_id(weights):
        missing.append(f"no weights ({weights!r} is neither a checkpoint directory nor a hub id like org/name)")
    if importlib.util.find_spec("lerobot") is None:
        missing.append("no LeRobot (pip install 'lerobot[pi]' in an environment with a torch it supports)")
    if not openpi_url:
        missing.append("no openpi server (--openpi-url ws://host:port serving the same checkpoint)")
    return missing


def _is_hub_id(s: str) -> bool:
    """``org/name`` (not a path: no leading ``/``, ``.`` or ``~``, exactly one ``/``)."""
    return s.count("/") == 1 and not s.startswith(("/", ".", "~")) and all(s.split("/"))


def make_obs(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32),
            "prompt": "put the bowl on the plate"}


class InProcess:
    """LeRobot's PI05Policy with the checkpoint's processors; our observation in, an (H, D) float32 chunk out."""

    def __init__(self, weights: str):
        import torch
        from lerobot.policies.factory import make_pre_post_processors
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy

        self.torch = torch
        self.policy = PI05Policy.from_pretrained(weights).to("cuda").eval()
        self.pre, self.post = make_pre_post_processors(
            self.policy.config, weights, preprocessor_overrides={"device_processor": {"device": "cuda"}})
        cfg = self.policy.config
        self.image_keys = list(cfg.image_features)[:2]  # our agent view and wrist camera, in its order
        if len(self.image_keys) < 2:
            raise ValueError(f"the checkpoint declares {len(self.image_keys)} camera(s); this check feeds two")
        self.state_key = "observation.state"

    def act(self, obs: dict, seed: int) -> np.ndarray:
        torch = self.torch
        batch: dict[str, Any] = {"task": [obs["prompt"]]}
        for key, ours in zip(self.image_keys, ("observation/image", "observation/wrist_image")):
            img = torch.from_numpy(obs[ours]).permute(2, 0, 1).float().div(255.0)
            batch[key] = img.unsqueeze(0)
        batch[self.state_key] = torch.from_numpy(obs["observation/state"]).unsqueeze(0)
        batch = self.pre(batch)
        torch.manual_seed(seed)
        with torch.inference_mode():
            chunk = self.policy.predict_action_chunk(batch)
        chunk = self.post(chunk)
        return np.asarray(chunk.float().cpu().numpy()[0], np.float32)


def compare(weights: str, openpi_url: str, n: int, slack: float, atol: float) -> dict:
    from dynamem.protocol import EpisodeContext
    from dynamem.server.adapters import make_backbone

    local = InProcess(weights)
    remote = make_backbone("openpi-remote", url=openpi_url, timeout_s=120)
    rows: list[dict] = []
    try:
        for i in range(n):
            obs = make_obs(i)
            ctx = EpisodeContext(f"gpu-check-{i}")  # openpi: one connection per episode
            remote.setup_episode(ctx)
            try:
                r = remote.act(obs, ctx).actions
            finally:
                remote.release(ctx)
            a, b = local.act(obs, seed=1000 + i), local.act(obs, seed=2000 + i)
            h, d = min(len(a), len(r)), min(a.shape[1], r.shape[1])
            diff = np.abs(a[:h, :d] - r[:h, :d])
            self_diff = float(np.abs(a[:h, :d] - b[:h, :d]).max())
            rows.append({"obs": i, "rows": h, "dims": d, "max_abs_diff": round(float(diff.max()), 5),
                         "mean_abs_diff": round(float(diff.mean()), 5), "self_max_abs_diff": round(self_diff, 5),
                         "ok": bool(diff.max() <= slack * self_diff + atol)})
    finally:
        remote.close()
    return {"compared": True, "compares": WOULD_COMPARE, "weights": weights, "openpi_url": openpi_url,
            "slack": slack, "atol": atol, "observations": rows, "passed": all(r["ok"] for r in rows)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", help="LeRobot pi05 checkpoint: a directory or a hub id (e.g. lerobot/pi05_libero)")
    p.add_argument("--openpi-url", help="an openpi server serving the same checkpoint, ws://host:port")
    p.add_argument("--n", type=int, default=8, help="observations to compare")
    p.add_argument("--slack", type=float, default=1.5, help="allowed multiple of the two-seed self-difference")
    p.add_argument("--atol", type=float, default=1e-3, help="absolute allowance on top")
    a = p.parse_args(argv)
    missing = missing_prerequisites(a.weights, a.openpi_url)
    if missing:
        print("gpu_check: no CUDA / no weights: nothing compared (" + "; ".join(missing) + ")", file=sys.stderr)
        print(json.dumps({"compared": False, "reason": "no CUDA / no weights: nothing compared",
                          "missing": missing, "would_compare": WOULD_COMPARE}, indent=2))
        return 0
    out = compare(a.weights, a.openpi_url, a.n, a.slack, a.atol)
    print(json.dumps(out, indent=2))
    return 0 if out["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
