"""What the study's collection saves by rendering the agent view alone (``collect_cameras``, one JSON object).

    MUJOCO_GL=egl .venv/bin/python bench/collect_cameras.py                 # ~4 min, 2 demos of each task
    MUJOCO_GL=egl .venv/bin/python bench/collect_cameras.py --demos 4 --tasks BinFill ReopenDrawer

For each task, real ``dynamem collect`` runs (one worker, the same seeds, 128 px) with both cameras (the
collection before ``collect_cameras``) and with the agent view alone (the study's default since), one after the
other in this run (the order alternates from task to task). It prints each task's collect wall time both ways,
the ratio ``agentview / both`` per task and over all, and checks that every dataset of the agent-view file (images, states, actions, privileged keys) is the
same bytes as in the two-camera file: the wrist image is the only difference, and nothing the study trains on
reads it. ``load_avg_1m`` is printed so a reader can judge how busy the machine was.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

TASKS = ("PickPlace", "PutBackBlock", "PressButtonN", "BinFill", "ReopenDrawer")
BOTH = ("agentview", "robot0_eye_in_hand")


def _collect(task: str, cams: tuple[str, ...], out: Path, demos: int, seed: int, size: int) -> float:
    cmd = [sys.executable, "-m", "dynamem.cli", "collect", task, "--episodes", str(demos), "--workers", "1",
           "--seed-start", str(seed), "--image-size", str(size), "--cameras", *cams, "-o", str(out),
           "--no-progress"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _datasets(path: Path) -> dict:
    import h5py

    out: dict = {}
    with h5py.File(path, "r") as f:
        f["data"].visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--demos", type=int, default=2, help="demos per task and camera set (default 2)")
    p.add_argument("--seed-start", type=int, default=1000)
    p.add_argument("--image-size", type=int, default=128)
    a = p.parse_args(argv)
    if a.demos < 1 or a.demos > 50:
        raise SystemExit("--demos must be in [1, 50]")
    rows, tot = {}, {"both": 0.0, "agentview": 0.0}
    with tempfile.TemporaryDirectory() as d:
        for i, task in enumerate(a.tasks):
            runs = [("both", BOTH), ("av", ("agentview",))]
            wall = {}
            for name, cams in (runs if i % 2 == 0 else runs[::-1]):   # alternate which goes first (warm-up, load)
                wall[name] = _collect(task, cams, Path(d) / f"{task}-{name}.h5", a.demos, a.seed_start,
                                      a.image_size)
            both, one = wall["both"], wall["av"]
            x, y = _datasets(Path(d) / f"{task}-both.h5"), _datasets(Path(d) / f"{task}-av.h5")
            extra = sorted(k.split("/obs/")[-1] for k in set(x) - set(y))
            same = set(y) <= set(x) and all(np.array_equal(x[k], y[k]) for k in y)
            if not same or set(extra) != {"observation/wrist_image"}:
                raise SystemExit(f"{task}: the agent-view file differs from the two-camera one beyond the wrist "
                                 f"image (extra datasets {extra}, same bytes {same})")
            rows[task] = {"both_s": round(both, 1), "agentview_s": round(one, 1), "ratio": round(one / both, 3)}
            tot["both"] += both
            tot["agentview"] += one
            print(json.dumps({task: rows[task]}), file=sys.stderr, flush=True)
    print(json.dumps({"demos_per_task": a.demos, "image_size": a.image_size, "tasks": rows,
                      "ratio_agentview_over_both": round(tot["agentview"] / tot["both"], 3),
                      "same_bytes_but_the_wrist_image": True, "load_avg_1m": round(os.getloadavg()[0], 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
