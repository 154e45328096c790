"""Simulation throughput: steps/s with 0/1/2 cameras, ms per camera, and 2-worker scaling (one JSON object).

    MUJOCO_GL=egl .venv/bin/python bench/sim.py            # ~2 min on 2 cores
    MUJOCO_GL=egl .venv/bin/python bench/sim.py --steps 100

Every figure comes from the same run: PickPlace driven by its scripted expert (re-reset when an episode
ends), each measurement in a fresh process after a warm-up.

- ``ms_per_camera``: (1/sps_1cam - 1/sps_0cam) at 128 px with our default render settings (no shadows, no
  reflections, no multisampling); ``cpu_ms_per_camera*``: the same from the process's CPU time, which other
  jobs on a shared machine disturb much less than wall time.
- ``ms_per_camera_shadows``: robosuite's default look (shadows, reflections, 4x MSAA), so
  ``fast_render_speedup`` is the saving measured here; ``ms_per_camera_antialias`` is our settings with MSAA on.
- ``scaling_2_workers``: total throughput of two simultaneous worker processes (1 camera, 128 px) over one
  worker alone (``LP_NUM_THREADS=1`` so llvmpipe does not fight the other worker for cores). It needs two idle
  cores to mean anything: ``load_avg_1m`` is printed so a reader can judge.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")


def _measure(kwargs: dict, steps: int, barrier=None, out=None) -> float:
    from dynamem.sim_eval.tasks import make_task

    env = make_task("PickPlace", **kwargs)
    seed = 0
    obs, _ = env.reset(seed=seed)
    expert = env.make_expert()
    expert.reset()

    def run(n):
        nonlocal obs, seed
        for _ in range(n):
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if term or trunc:
                seed += 1
                obs, _ = env.reset(seed=seed)
                expert.reset()

    run(10)  # warm-up: first renders allocate buffers
    if barrier is not None:
        barrier.wait()
    t0, c0 = time.perf_counter(), time.process_time()
    run(steps)
    sps = steps / (time.perf_counter() - t0)
    cpu_ms = 1000.0 * (time.process_time() - c0) / steps
    env.close()
    if out is not None:
        out.put((sps, cpu_ms))
    return sps


CPU_MS: dict[str, float] = {}


def _in_process(kwargs: dict, steps: int, n_proc: int = 1, label: str | None = None) -> float:
    """Total steps/s of ``n_proc`` simultaneous processes (CPU ms per step of the first kept in CPU_MS)."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    barrier = ctx.Barrier(n_proc)
    procs = [ctx.Process(target=_measure, args=(kwargs, steps, barrier, q)) for _ in range(n_proc)]
    for p in procs:
        p.start()
    vals = [q.get(timeout=900) for _ in procs]
    for p in procs:
        p.join()
    if label:
        CPU_MS[label] = vals[0][1]
    return float(sum(v[0] for v in vals))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args(argv)
    n = args.steps
    cam1, cam2 = ("agentview",), ("agentview", "robot0_eye_in_hand")
    r: dict[str, float] = {}
    r["steps_per_s_0cam"] = _in_process({"cameras": ()}, n * 2, label="0cam")
    r["steps_per_s_1cam_128"] = _in_process({"cameras": cam1, "image_size": 128}, n, label="1cam")
    r["steps_per_s_2cam_128"] = _in_process({"cameras": cam2, "image_size": 128}, n, label="2cam")
    r["steps_per_s_1cam_256"] = _in_process({"cameras": cam1, "image_size": 256}, n, label="256")
    r["steps_per_s_1cam_128_shadows"] = _in_process({"cameras": cam1, "image_size": 128, "fast_render": False,
                                                     "antialias": True}, n, label="shadows")
    r["steps_per_s_1cam_128_antialias"] = _in_process({"cameras": cam1, "image_size": 128, "antialias": True}, n,
                                                      label="antialias")
    two = _in_process({"cameras": cam1, "image_size": 128}, n, n_proc=2)
    r["steps_per_s_2workers_1cam_128"] = two
    r["scaling_2_workers"] = two / r["steps_per_s_1cam_128"]

    def ms(sps, base=r["steps_per_s_0cam"], cams=1):
        return 1000.0 * (1.0 / sps - 1.0 / base) / cams

    r["ms_per_step_physics"] = 1000.0 / r["steps_per_s_0cam"]
    r["ms_per_camera"] = ms(r["steps_per_s_1cam_128"])
    r["ms_per_camera_2cam"] = ms(r["steps_per_s_2cam_128"], cams=2)
    r["ms_per_camera_256"] = ms(r["steps_per_s_1cam_256"])
    r["ms_per_camera_shadows"] = ms(r["steps_per_s_1cam_128_shadows"])
    r["ms_per_camera_antialias"] = ms(r["steps_per_s_1cam_128_antialias"])
    r["fast_render_speedup"] = r["ms_per_camera_shadows"] / r["ms_per_camera"]
    # CPU time of the measuring process: less sensitive than wall time to other jobs on a shared machine
    r["cpu_ms_per_camera"] = CPU_MS["1cam"] - CPU_MS["0cam"]
    r["cpu_ms_per_camera_2cam"] = (CPU_MS["2cam"] - CPU_MS["0cam"]) / 2
    r["cpu_ms_per_camera_256"] = CPU_MS["256"] - CPU_MS["0cam"]
    r["cpu_ms_per_camera_shadows"] = CPU_MS["shadows"] - CPU_MS["0cam"]
    r["cpu_ms_per_camera_antialias"] = CPU_MS["antialias"] - CPU_MS["0cam"]
    r["cpu_fast_render_speedup"] = r["cpu_ms_per_camera_shadows"] / r["cpu_ms_per_camera"]
    r["cpu_ms_per_step_physics"] = CPU_MS["0cam"]
    r["load_avg_1m"] = os.getloadavg()[0]
    r["cpus"] = os.cpu_count()
    r["steps"] = n
    print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
