"""What a float16 export (``dynamem export``) changes in a memvla checkpoint's behaviour. Prints one JSON object.

    .venv/bin/python bench/memvla_half.py SRC.safetensors HALF.safetensors --demos D.h5 --cache C.h5 [...]

Runs the float32 network and its float16 export on the same observations: every ``--stride``-th step of the demo
episodes, as the server sees them behind DynaMem (memory keys from the offline cache, :func:`sample_obs`), plus
the same steps with the memory zeroed. Keys:

- ``max_action_change`` / ``mean_action_change``: |a_half - a_float32| over every action component of every
  chunk (the action units of the demos);
- ``baseline_mean_error``: the float32 network's own mean |a - demo action| on the same steps (the first action
  of each chunk against the demo's), measured in this run; ``change_vs_error`` = mean change / that baseline;
- ``decision_agreement``: the fraction of steps where the memory heads' decision (argmax hidden variable, argmax
  stages done) is the same in both networks (1.0 means the belief the trunk is fed never flips);
- ``steps``, ``seconds``.
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src")
    ap.add_argument("half")
    ap.add_argument("--demos", action="append", required=True)
    ap.add_argument("--cache", action="append", required=True)
    ap.add_argument("--stride", type=int, default=7)
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args(argv)

    import numpy as np
    import torch
    from dynamem.memory.encoders import pin_torch_threads
    from dynamem.memvla.checkpoint import load_checkpoint
    from dynamem.memvla.model import prepare_batch
    from dynamem.memvla.train import load_training_data, sample_obs

    pin_torch_threads(1)
    t0 = time.time()
    full, half = load_checkpoint(args.src), load_checkpoint(args.half)
    data = load_training_data(args.demos, args.cache, scene=bool(full.cfg.scene_keys))
    items = [(ep, t, z) for ep in data.episodes for t in range(0, len(ep.actions), args.stride) for z in (0, 1)]
    changes, errors, agree = [], [], []

    def run(net, obs):
        b = prepare_batch(obs, net.cfg)
        with torch.inference_mode():
            return net(b.image, b.state, b.prompt, b.latents, b.mask, b.times, b.scene, prev_action=b.prev_action)

    for i in range(0, len(items), args.batch):
        part = items[i:i + args.batch]
        obs = [sample_obs(ep, t, zeroed=bool(z)) for ep, t, z in part]
        a, h = run(full, obs), run(half, obs)
        changes.append((h["actions"] - a["actions"]).abs().reshape(len(part), -1).numpy())
        demo = np.stack([ep.actions[t] for ep, t, _ in part])
        errors.append(np.abs(a["actions"][:, 0].numpy() - demo))
        if "task_logits" in a:
            same = ((a["task_logits"].argmax(-1) == h["task_logits"].argmax(-1))
                    & (a["stage_logits"].argmax(-1) == h["stage_logits"].argmax(-1)))
            agree.append(same.numpy())
    ch, err = np.concatenate(changes), np.concatenate(errors)
    out = {"steps": len(items), "max_action_change": float(ch.max()), "mean_action_change": float(ch.mean()),
           "baseline_mean_error": float(err.mean()), "change_vs_error": float(ch.mean() / err.mean()),
           "decision_agreement": float(np.concatenate(agree).mean()) if agree else None,
           "seconds": round(time.time() - t0, 1)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
