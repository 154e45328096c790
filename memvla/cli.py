"""``dynamem train``: train the memvla policy from demos and their offline memory caches.

    dynamem collect PutBackBlock --episodes 50 -o pbb.h5
    dynamem memory cache pbb.h5 -o pbb.cache.h5
    dynamem train --demos pbb.h5 --cache pbb.cache.h5 --out runs/memvla-mem --arm memory --steps 2000
    dynamem serve memvla --arg checkpoint=runs/memvla-mem/model.safetensors --memory dynamem

Several tasks: repeat ``--demos``/``--cache`` in the same order (one multi-task model). Running the same command
again resumes from the last checkpoint in ``--out``.
"""

from __future__ import annotations

import argparse
import sys


def register(sub) -> None:
    from .study import register as register_study

    register_study(sub)
    p = sub.add_parser("train", help="train the memvla memory policy (demos + offline memory cache)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", action="append", required=True, help="demo file from `dynamem collect` (repeat)")
    p.add_argument("--cache", action="append", required=True,
                   help="its cache from `dynamem memory cache` (repeat, same order as --demos)")
    p.add_argument("--out", required=True, help="run folder: model.safetensors, train_state, loss.jsonl/png")
    p.add_argument("--arm", choices=("memory", "control"), default="memory",
                   help="memory: read the bank; control: the same run with memory zeroed throughout")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dim", type=int, default=128, help="network width")
    p.add_argument("--chunk-len", type=int, default=10, help="actions per chunk H")
    p.add_argument("--history-dropout", type=float, default=0.0, help="P(a sample's memory is zeroed)")
    p.add_argument("--slot-dropout", type=float, default=0.0, help="P(each valid memory slot is masked)")
    p.add_argument("--upweight", type=float, default=1.0, help="sampling weight of steps marked by --upweight-key")
    p.add_argument("--upweight-key", default="memory_critical",
                   help="per-demo (T,) bool dataset marking memory-critical steps")
    p.add_argument("--balance-tasks", action="store_true",
                   help="draw every task (the demo files' env) with the same total weight, instead of in "
                        "proportion to its steps")
    p.add_argument("--aux-progress", type=float, default=0.0, help="weight of the progress-bin loss")
    p.add_argument("--aux-past", type=float, default=0.0, help="weight of the past-action (PTP) loss")
    p.add_argument("--progress-bins", type=int, default=10)
    p.add_argument("--no-prev-action", action="store_true",
                   help="do not read observation/prev_action (the previously executed action)")
    p.add_argument("--prev-action-dropout", type=float, default=0.0,
                   help="P(a training sample's observation/prev_action is zeroed): the scene has to explain the "
                        "action there (against copying the previous action; docs/memvla.md)")
    p.add_argument("--no-scene", action="store_true", help="do not read the scene vector (privileged/* keys)")
    p.add_argument("--mem-pool", type=int, default=4,
                   help="each memory latent is average-pooled to N x N cells before its encoder")
    p.add_argument("--inject", choices=("trunk", "decision", "belief"), default="trunk",
                   help="trunk: the memory readout is added to the trunk features (gated); decision: memory only "
                        "feeds a label-supervised decision vector and a gated action residual; belief: the memory "
                        "heads' decision (hidden variable, stages done) conditions the whole trunk through the "
                        "gate (docs/memvla.md)")
    p.add_argument("--belief-teacher", type=float, default=0.5,
                   help="--inject belief: per-sample probability that the trunk is fed the labels rather than the "
                        "memory heads' own decision")
    p.add_argument("--head-scene", action="store_true",
                   help="--inject belief: the memory heads also read the current scene vector and proprio")
    p.add_argument("--head-prev-action", action="store_true",
                   help="--inject belief --head-scene: the memory heads also read observation/prev_action (tells a "
                        "press just made from one about to be made)")
    p.add_argument("--gate-scale", type=float, default=1.0,
                   help="--inject belief: the gate is tanh(scale * gate) (still 0 at init); > 1 opens it sooner, "
                        "before the trunk has fitted the demos without the belief")
    p.add_argument("--aux-task", type=float, default=0.0,
                   help="--inject decision/belief: weight of the hidden-variable loss from memory")
    p.add_argument("--aux-stage", type=float, default=0.0,
                   help="--inject decision/belief: weight of the stages-completed loss from memory")
    p.add_argument("--init-from", default="", help="start from this memvla checkpoint's weights (shared names)")
    p.add_argument("--freeze-trunk", action="store_true",
                   help="keep the trunk and action head of --init-from fixed (train the memory path only)")
    p.add_argument("--checkpoint-every", type=int, default=500)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--action-head", choices=("regression", "flow"), default="regression",
                   help="regression: one pass, L1 (every committed checkpoint); flow: flow matching (pi0-style), "
                        "integrated from zero in --flow-steps Euler steps (docs/memvla.md)")
    p.add_argument("--flow-steps", type=int, default=10, help="Euler steps of the flow head at inference")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--stream-frames", action="store_true",
                   help="read each batch's camera frames from the demo files instead of holding every frame in "
                        "memory (the same batches, bit for bit; for data that does not fit, or two arms side by "
                        "side sharing the page cache)")
    p.add_argument("--frames-cache", default="", metavar="DIR",
                   help="prep every camera frame once into a memory-mapped file per demo file in DIR, which every "
                        "training process on the machine shares (48 KiB a step at 64 px, on disk and in the page "
                        "cache); the same batches bit for bit, without --stream-frames' reads and prep per batch "
                        "(docs/memvla.md, \"Determinism and limits\")")
    p.set_defaults(func=_run, resumable=True)

    e = sub.add_parser("export", help="re-write a memvla checkpoint (e.g. float16 parameters, half the size)",
                       description="Re-write a memvla checkpoint with its parameters in --dtype (the buffers, "
                                   "which hold the data normalisation, stay float32). Prints the sizes and the "
                                   "largest change to any parameter. The training metadata is kept, plus "
                                   "exported_from (the source's file name and sha256).")
    e.add_argument("src", help="a .safetensors file from `dynamem train`")
    e.add_argument("-o", "--out", required=True, help="where to write the exported checkpoint")
    e.add_argument("--dtype", choices=("float16", "float32"), default="float16")
    e.set_defaults(func=_run_export)


def _run_export(args) -> int:
    import hashlib
    from pathlib import Path

    import torch

    from .checkpoint import CheckpointError, load_checkpoint, read_metadata, save_checkpoint

    src, out = Path(args.src), Path(args.out)
    try:
        net = load_checkpoint(src)
        meta = {k: v for k, v in read_metadata(src).items() if k not in ("format", "config", "dtype")}
        if src.resolve() == out.resolve():
            raise ValueError("--out must differ from the source checkpoint")
        meta["exported_from"] = f"{src.name} sha256={hashlib.sha256(src.read_bytes()).hexdigest()}"
        save_checkpoint(out, net, meta, dtype=args.dtype)
        back = load_checkpoint(out)
    except (ValueError, FileNotFoundError, OSError, CheckpointError) as exc:
        print(f"dynamem export: {exc}", file=sys.stderr)
        return 2
    before = dict(net.named_parameters())
    worst, rel = 0.0, 0.0   # the largest absolute change, and the largest relative to its own tensor's scale
    with torch.no_grad():
        for k, v in back.named_parameters():
            if not v.numel():
                continue
            d, scale = (v - before[k]).abs().max().item(), before[k].abs().max().item()
            worst, rel = max(worst, d), max(rel, d / scale if scale else 0.0)
    print(f"{src} ({src.stat().st_size / 1e6:.2f} MB) -> {out} ({out.stat().st_size / 1e6:.2f} MB, "
          f"{args.dtype}); largest parameter change {worst:.3g}, at most {rel:.2%} of a tensor's largest value")
    return 0


def train_config(args):
    """The :class:`~dynamem.memvla.train.TrainConfig` of parsed ``dynamem train`` flags (raises ValueError)."""
    from .train import TrainConfig

    return TrainConfig(demos=tuple(args.demos), caches=tuple(args.cache), out=args.out, arm=args.arm,
                      steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup=args.warmup,
                      seed=args.seed, dim=args.dim, chunk_len=args.chunk_len,
                      history_dropout=args.history_dropout, slot_dropout=args.slot_dropout,
                      upweight=args.upweight, upweight_key=args.upweight_key, aux_progress=args.aux_progress,
                      aux_past=args.aux_past, progress_bins=args.progress_bins,
                      prev_action=not args.no_prev_action, prev_action_dropout=args.prev_action_dropout,
                      scene=not args.no_scene, inject=args.inject,
                      belief_teacher=args.belief_teacher, head_scene=args.head_scene,
                      head_prev_action=args.head_prev_action,
                      gate_scale=args.gate_scale, mem_pool=args.mem_pool, aux_task=args.aux_task,
                      aux_stage=args.aux_stage, init_from=args.init_from,
                      freeze_trunk=args.freeze_trunk,
                      checkpoint_every=args.checkpoint_every, log_every=args.log_every, threads=args.threads,
                      progress=not args.no_progress, stream_frames=args.stream_frames, frames_cache=args.frames_cache,
                      balance_tasks=args.balance_tasks, action_head=args.action_head,
                      flow_steps=args.flow_steps)


def _run(args) -> int:
    from dynamem.lifetime import sigterm_exits

    from .train import train

    try:
        cfg = train_config(args)
        with sigterm_exits():       # a SIGTERM (the study stopping its children) unwinds: temporary files go
            train(cfg)
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"dynamem train: {exc}", file=sys.stderr)
        return 2
    return 0
