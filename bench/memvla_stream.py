"""What streaming the training frames (``dynamem train --stream-frames``) and mapping them prepped from a shared
file (``--frames-cache``) cost and save, against holding every frame in memory (the default), measured in the
same run. Prints one JSON object.

    .venv/bin/python bench/memvla_stream.py --demos D.h5 --cache C.h5 [--demos ... --cache ...] --steps 60

Each mode trains the same short run (``--steps``, batch 64, one thread, the study's network) in a fresh process:

- ``peak_rss_mib``: the process's peak resident size (``ru_maxrss``), loading included: what the frames cost;
- ``final_anon_mib``: the process's own memory at the end (``RssAnon``): the resident size less the pages of
  mapped files, which a mapped run's frames are (shared with every process that maps the same file);
- ``final_rss_mib``: the resident size at the last step (the loss log's ``rss_mib``), and ``rss_growth_mib`` its
  growth over the second half of the steps: a steady state should not grow (the default h5py chunk cache grew a
  streamed run by about 6 MB/s; give enough ``--steps`` to see minutes of training);
- ``s_per_step``: mean wall time of a training step after the first (from the run's per-step loss log);
- ``ratio_*``: streamed / held, ``ratio_mapped_*``: mapped / held and ``ratio_mapped_vs_streamed_s_per_step``;
  ``same_weights``: the three runs' checkpoints are equal tensor for tensor (the batches are the same bytes
  whichever way the frames are read). ``s_to_first_step``: loading, and for the mapped run building
  its file (outside the step times; the file is in the run's temporary folder and is removed with it).

The page cache is not counted in any mode: a streamed run's frames live there, and a mapped run's prepped ones,
shared by every process that reads the same files (two arms side by side); the OS may evict them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

_CHILD = r"""
import json, resource, sys
from dynamem.memvla.train import TrainConfig, train
a = json.loads(sys.argv[1])
built = []
s = train(TrainConfig(demos=tuple(a["demos"]), caches=tuple(a["caches"]), out=a["out"], steps=a["steps"],
                      batch_size=64, dim=128, lr=1e-3, inject="belief", aux_task=1.0, aux_stage=1.0,
                      head_scene=True, head_prev_action=True, gate_scale=10.0, mem_pool=8, upweight=3.0,
                      log_every=1, checkpoint_every=10**9, threads=1, progress=False,
                      stream_frames=a["mode"] == "streamed",
                      frames_cache=a["out"] + "-frames" if a["mode"] == "mapped" else ""),
          log=lambda m: built.append(m) if "prepping" in m else None)
rows = [json.loads(x) for x in open(a["out"] + "/loss.jsonl")]
steps = (rows[-1]["wall_s"] - rows[0]["wall_s"]) / max(1, len(rows) - 1)
half = rows[len(rows) // 2]
anon = next(int(x.split()[1]) / 1024 for x in open("/proc/self/status") if x.startswith("RssAnon:"))
print(json.dumps({"peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "final_anon_mib": round(anon, 1),
                  "final_rss_mib": rows[-1]["rss_mib"],
                  "rss_growth_mib": round(rows[-1]["rss_mib"] - half["rss_mib"], 1),
                  "s_per_step": steps, "samples": s["samples"], "s_to_first_step": round(rows[0]["wall_s"], 1),
                  "built_frames": bool(built)}))
"""


MODES = ("held", "streamed", "mapped")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", action="append", required=True)
    ap.add_argument("--cache", action="append", required=True)
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args(argv)
    if len(args.demos) != len(args.cache):
        ap.error("give one --cache per --demos")

    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in MODES:
            spec = {"demos": args.demos, "caches": args.cache, "out": str(Path(tmp) / mode), "steps": args.steps,
                    "mode": mode}
            res = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(spec)], capture_output=True, text=True,
                                 check=False, timeout=3600)
            if res.returncode:
                print(res.stderr[-3000:], file=sys.stderr)
                return 1
            out[mode] = json.loads(res.stdout.strip().splitlines()[-1])
        from safetensors.torch import load_file

        a, *others = (load_file(str(Path(tmp) / m / "model.safetensors")) for m in MODES)
        out["same_weights"] = all(sorted(a) == sorted(b) and all(bool((a[k] == b[k]).all()) for k in a)
                                  for b in others)
    out["ratio_peak_rss"] = round(out["streamed"]["peak_rss_mib"] / out["held"]["peak_rss_mib"], 3)
    out["ratio_s_per_step"] = round(out["streamed"]["s_per_step"] / out["held"]["s_per_step"], 3)
    out["ratio_mapped_anon"] = round(out["mapped"]["final_anon_mib"] / out["held"]["final_anon_mib"], 3)
    out["ratio_mapped_s_per_step"] = round(out["mapped"]["s_per_step"] / out["held"]["s_per_step"], 3)
    out["ratio_mapped_vs_streamed_s_per_step"] = round(out["mapped"]["s_per_step"] / out["streamed"]["s_per_step"],
                                                       3)
    out["steps"] = args.steps
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
