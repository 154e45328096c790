"""``dynamem report runs/X [runs/Y ...]``: merge shards, tables with 95% intervals, plots, chosen videos, and
the page people look at (report.html).

Output (``RUN/report/`` by default)::

    report.html      the page: every arm in one plot per metric, per task a seed picker with that seed's
                     rollouts of every arm side by side (synchronised, the stage timeline under each),
                     what the memory held (anchor lane and stored frames; "masked" on the zeroed arm), the
                     run's facts, the tables below (sim_eval.report_html; rollouts/, memory/, plots/arms-*)
    report.md        a table per task (every arm: episodes, CSR and TSR with 95% intervals, steps, rtt);
                     with arms memory / zeroed / control the thesis's three-arm table (Table 5.1 layout:
                     control, memory, zeroed, Δ memory − control, Δ memory − zeroed), for CSR and TSR
    summary.json     the same numbers, machine-readable
    plots/<arm>.png  CSR and TSR per task with 95% interval whiskers
    videos/<arm>/<task>-first-success.mp4, -first-failure.mp4   (copied from the runs' recorded MP4s)

Intervals: TSR (a proportion) — Wilson score interval; CSR (a mean of per-episode scores in [0, 100]) —
Student t interval (clipped to [0, 100]); differences — Newcombe's hybrid score interval for Δ TSR, Welch's
t interval for Δ CSR. Merging refuses conflicting duplicates (:func:`sim_eval.results.merge_records`).
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from dynamem.atomic import write_text

from .results import merge_records, read_run

__all__ = [
    "THREE_ARMS",
    "build_summary",
    "load_records",
    "newcombe_diff",
    "render_markdown",
    "t_interval",
    "welch_diff",
    "wilson",
    "write_report",
]

Z95 = 1.959963984540054
THREE_ARMS = ("control", "memory", "zeroed")


def _t_crit(df: int) -> float:
    if df <= 0:
        return float("nan")
    try:
        from scipy.stats import t

        return float(t.ppf(0.975, df))
    except ImportError:  # pragma: no cover - scipy comes with robosuite
        return Z95


def wilson(k: int, n: int) -> tuple[float, float]:
    """95% Wilson score interval of a proportion k/n, in %."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    den = 1 + Z95 ** 2 / n
    centre = (p + Z95 ** 2 / (2 * n)) / den
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95 ** 2 / (4 * n * n)) / den
    return (100 * max(0.0, centre - half), 100 * min(1.0, centre + half))


def t_interval(values: Sequence[float], lo: float = 0.0, hi: float = 100.0) -> tuple[float, float]:
    """95% Student t interval of a mean (clipped to [lo, hi]); a single value has no interval (nan)."""
    v = np.asarray(values, dtype=float)
    if len(v) < 2:
        return (float("nan"), float("nan"))
    m, se = float(v.mean()), float(v.std(ddof=1) / math.sqrt(len(v)))
    h = _t_crit(len(v) - 1) * se
    return (max(lo, m - h), min(hi, m + h))


def newcombe_diff(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float, float]:
    """Δ = p1 − p2 (in % points) with Newcombe's hybrid score 95% interval."""
    if not n1 or not n2:
        return (float("nan"),) * 3
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = (x / 100 for x in wilson(k1, n1))
    l2, u2 = (x / 100 for x in wilson(k2, n2))
    d = p1 - p2
    lo = d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)
    hi = d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)
    return (100 * d, 100 * lo, 100 * hi)


def welch_diff(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """Δ = mean(a) − mean(b) with Welch's t 95% interval."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if not len(a) or not len(b):
        return (float("nan"),) * 3
    d = float(a.mean() - b.mean())
    if len(a) < 2 or len(b) < 2:
        return (d, float("nan"), float("nan"))
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    if se == 0:
        return (d, d, d)
    df = (va + vb) ** 2 / ((va ** 2 / (len(a) - 1)) + (vb ** 2 / (len(b) - 1)))
    h = _t_crit(max(1, int(df))) * se
    return (d, d - h, d + h)


# --------------------------------------------------------------------------------------------- data
def load_records(run_dirs: Sequence[Path]) -> tuple[list[dict], int, dict]:
    """Merged records of all runs, duplicates dropped, and where each record came from."""
    sources = []
    origin: dict[tuple, Path] = {}
    for d in run_dirs:
        d = Path(d)
        if not (d / "results").is_dir():
            raise ValueError(f"{d} is not a run directory (no results/); run `dynamem eval -o {d}` first")
        for path, rec in read_run(d):
            sources.append((f"{path}", {**rec, "_run": str(d)}))
    records, dups = merge_records(sources)
    for r in records:
        origin[(r["arm"], r["task"], r["seed"])] = Path(r.pop("_run"))
    return records, dups, origin


def _fmt(x: float, nd: int = 1) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _ci(lo: float, hi: float) -> str:
    # a t interval over episodes that all scored the same is degenerate ([x, x]): show none rather than a
    # false certainty
    return "" if math.isnan(lo) or lo == hi else f" [{lo:.0f}, {hi:.0f}]"


def _stage_names(rs: Sequence[Mapping]) -> list[str] | None:
    """The task's stage names when every episode has the same ones, else None (PressButtonN's stages depend
    on its N, so stage k means different things in different episodes and is not tabulated)."""
    names = {tuple(r.get("stage_names") or ()) for r in rs}
    return list(names.pop()) if len(names) == 1 and () not in names else None


def _stage_rates(rs: Sequence[Mapping]) -> list[float]:
    """% of episodes that completed stage k (strict order: stages_completed > k), over episodes having it."""
    n = max(r.get("num_stages", 0) for r in rs)
    out = []
    for k in range(n):
        have = [r for r in rs if r.get("num_stages", 0) > k]
        out.append(100.0 * sum(r["stages_completed"] > k for r in have) / len(have) if have else float("nan"))
    return out


def _plan_order(run_dirs: Sequence[Path]) -> tuple[list[str], list[str]]:
    """Task and arm order of the runs' plans (run.json), so the report follows the order they were asked in."""
    tasks: list[str] = []
    arms: list[str] = []
    for d in run_dirs:
        p = Path(d) / "run.json"
        if p.exists():
            try:
                m = json.loads(p.read_text())
            except ValueError:
                continue
            tasks += [t for t in m.get("tasks", []) if t not in tasks]
            arms += [a["name"] for a in m.get("arms", []) if a.get("name") not in arms]
    return tasks, arms


def _ordered(found: Sequence[str], order: Sequence[str]) -> list[str]:
    return [x for x in order if x in found] + [x for x in found if x not in order]


def build_summary(records: Sequence[Mapping], task_order: Sequence[str] = (),
                  arm_order: Sequence[str] = ()) -> dict:
    """Per arm and task: n, CSR/TSR with intervals, steps, server timing; per arm: overall and serving share."""
    arms: list[str] = _ordered(list(dict.fromkeys(r["arm"] for r in records)), arm_order)
    tasks: list[str] = _ordered(list(dict.fromkeys(r["task"] for r in records)), task_order)
    by: dict[tuple[str, str], list] = {}
    for r in records:
        by.setdefault((r["arm"], r["task"]), []).append(r)
    cells: dict[str, dict[str, dict]] = {}
    for (arm, task), rs in by.items():
        csr = [float(r["csr"]) for r in rs]
        k = sum(bool(r["success"]) for r in rs)
        rtts = [r["server"]["rtt_ms"] for r in rs if r.get("server", {}).get("rtt_ms") is not None]
        cells.setdefault(arm, {})[task] = {
            "policy": rs[0].get("policy"), "n": len(rs), "successes": k,
            "csr": float(np.mean(csr)), "csr_ci": t_interval(csr),
            "tsr": 100.0 * k / len(rs), "tsr_ci": wilson(k, len(rs)),
            "steps": float(np.mean([r["steps"] for r in rs])),
            "rtt_ms": float(np.mean(rtts)) if rtts else None,
            "seeds": sorted(int(r["seed"]) for r in rs),
            "stage_names": _stage_names(rs),
            "stage_rates": _stage_rates(rs),
            "csr_values": csr, "success_values": [bool(r["success"]) for r in rs],
        }
    overall = {}
    for arm in arms:
        rs = [r for r in records if r["arm"] == arm]
        steps = sum(r["steps"] for r in rs)
        serving = sum((r.get("server", {}).get("serving_s") or 0.0) for r in rs)
        step_s = sum(r["steps"] * (r.get("env_ms_per_step", 0) + r.get("policy_ms_per_step", 0)) / 1e3 for r in rs)
        wall = sum(r["wall_s"] for r in rs)
        waits = [float(r["sim_wait_share"]) for r in rs if r.get("sim_wait_share") is not None]
        leads = sorted({int(r.get("lead") or 0) for r in rs})
        overall[arm] = {"episodes": len(rs), "csr": float(np.mean([r["csr"] for r in rs])),
                        "tsr": 100.0 * float(np.mean([r["success"] for r in rs])),
                        "serving_share_of_step": serving / step_s if step_s else None,
                        # the share of steps on which the sim waited for the server, mean over episodes
                        "sim_wait_share": float(np.mean(waits)) if waits else None, "lead": leads,
                        "episode_wall_s_mean": wall / len(rs), "steps": steps}
    three = None
    identical = None
    if "memory" in cells and "zeroed" in cells:
        # the thesis's "is the memory used?" diagnostic at episode level: same seed, memory vs masked memory
        mem = {(r["task"], r["seed"]): r for r in records if r["arm"] == "memory"}
        zer = {(r["task"], r["seed"]): r for r in records if r["arm"] == "zeroed"}
        pairs = sorted(set(mem) & set(zer))
        same = [k for k in pairs if (mem[k]["steps"], mem[k].get("completion_steps"), mem[k]["success"])
                == (zer[k]["steps"], zer[k].get("completion_steps"), zer[k]["success"])]
        identical = {"pairs": len(pairs), "identical": len(same)}
    if all(a in cells for a in THREE_ARMS):
        three = {}
        for task in tasks:
            if not all(task in cells[a] for a in THREE_ARMS):
                continue
            c, m, z = (cells[a][task] for a in THREE_ARMS)
            three[task] = {
                "csr": {a: cells[a][task]["csr"] for a in THREE_ARMS},
                "tsr": {a: cells[a][task]["tsr"] for a in THREE_ARMS},
                "d_mc_csr": welch_diff(m["csr_values"], c["csr_values"]),
                "d_mz_csr": welch_diff(m["csr_values"], z["csr_values"]),
                "d_mc_tsr": newcombe_diff(m["successes"], m["n"], c["successes"], c["n"]),
                "d_mz_tsr": newcombe_diff(m["successes"], m["n"], z["successes"], z["n"]),
            }
        if three:
            macro = {a: float(np.mean([three[t]["csr"][a] for t in three])) for a in THREE_ARMS}
            macro_t = {a: float(np.mean([three[t]["tsr"][a] for t in three])) for a in THREE_ARMS}
            three["__macro__"] = {"csr": macro, "tsr": macro_t,
                                  "d_mc_csr": (macro["memory"] - macro["control"],),
                                  "d_mz_csr": (macro["memory"] - macro["zeroed"],),
                                  "d_mc_tsr": (macro_t["memory"] - macro_t["control"],),
                                  "d_mz_tsr": (macro_t["memory"] - macro_t["zeroed"],)}
    return {"arms": arms, "tasks": tasks, "cells": cells, "overall": overall, "three_arm": three,
            "memory_vs_zeroed": identical}


def render_markdown(summary: Mapping, runs: Sequence[Path], dups: int, videos: Mapping, plots: Mapping) -> str:
    """report.md: the header, one section per task, the three-arm tables, the memory-use check, per arm."""
    out = _md_header(summary, runs, dups)
    for task in summary["tasks"]:
        out += _md_task(summary, task, videos)
    out += _md_three_arm(summary.get("three_arm"))
    out += _md_memory_used(summary.get("memory_vs_zeroed"))
    out += _md_per_arm(summary["overall"])
    if plots:
        out += ["## Plots", ""] + [f"![{arm}]({p})" for arm, p in plots.items()] + [""]
    return "\n".join(out)


def _md_header(summary: Mapping, runs: Sequence[Path], dups: int) -> list[str]:
    n = sum(c["n"] for a in summary["cells"].values() for c in a.values())
    return ["# Evaluation report", "",
            f"Runs: {', '.join(str(r) for r in runs)} — {n} episodes, arms {', '.join(summary['arms'])}"
            + (f"; {dups} duplicate record(s) merged" if dups else "") + ".", "",
            ("CSR = % of stages completed in order (mean over episodes; 95% Student t interval); "
             "TSR = % of episodes with every stage and no fail (95% Wilson interval). No interval is shown where "
             "every episode scored the same (a t interval is degenerate there)."), ""]


def _md_task(summary: Mapping, task: str, videos: Mapping) -> list[str]:
    """One task: the arms table, stage-level completion, links to its chosen videos."""
    cells, arms = summary["cells"], summary["arms"]
    out = [f"## {task}", "", "| arm | policy | episodes | CSR % [95% CI] | TSR % [95% CI] | steps | rtt ms |",
           "|---|---|---:|---|---|---:|---:|"]
    for arm in arms:
        c = cells.get(arm, {}).get(task)
        if c is None:
            continue
        out.append(f"| {arm} | {c['policy']} | {c['n']} | {_fmt(c['csr'])}{_ci(*c['csr_ci'])} | "
                   f"{_fmt(c['tsr'])}{_ci(*c['tsr_ci'])} | {_fmt(c['steps'], 0)} | {_fmt(c['rtt_ms'], 2)} |")
    out += _md_stages(cells, [a for a in arms if task in cells.get(a, {})], task)
    vids = [(arm, kind, v) for (arm, t, kind), v in videos.items() if t == task]
    if vids:
        out.append("")
        out += [f"- {arm}, first {kind} (seed {v['seed']}): [{v['path']}]({v['path']})"
                for arm, kind, v in sorted(vids)]
    out.append("")
    return out


def _md_stages(cells: Mapping, present: Sequence[str], task: str) -> list[str]:
    per_arm = {tuple(cells[a][task]["stage_names"] or ()) for a in present}
    names = list(per_arm.pop()) if len(per_arm) == 1 else []
    if not names:
        return []
    out = ["", "Stage-level completion (% of episodes that completed each stage, in order):", "",
           "| stage | " + " | ".join(present) + " |", "|---|" + "---:|" * len(present)]
    for k, name in enumerate(names):
        vals = []
        for a in present:
            rates = cells[a][task]["stage_rates"]
            vals.append(_fmt(rates[k], 0) if k < len(rates) else "–")
        out.append(f"| {k + 1}. {name} | " + " | ".join(vals) + " |")
    return out


def _delta(x) -> str:
    """A difference with its 95% interval (none where the interval is degenerate)."""
    return f"{x[0]:+.1f}" + ("" if len(x) < 3 or math.isnan(x[1]) or x[1] == x[2]
                             else f" [{x[1]:+.0f}, {x[2]:+.0f}]")


def _md_three_arm(three: Mapping | None) -> list[str]:
    if not three:
        return []
    out: list[str] = []
    for metric in ("csr", "tsr"):
        out += [f"## Three-arm comparison ({metric.upper()}, %; DynaMem thesis Table 5.1 layout)", "",
                "control = no-memory policy; zeroed = the memory policy with its memory masked per request. "
                "Δ with 95% interval " + ("(Welch t)." if metric == "csr" else "(Newcombe)."), "",
                "| task | control | memory | zeroed | Δ memory − control | Δ memory − zeroed |",
                "|---|---:|---:|---:|---|---|"]
        for task, row in three.items():
            name = "**macro mean**" if task == "__macro__" else task
            v = row[metric]
            out.append(f"| {name} | {v['control']:.1f} | {v['memory']:.1f} | {v['zeroed']:.1f} | "
                       f"{_delta(row[f'd_mc_{metric}'])} | {_delta(row[f'd_mz_{metric}'])} |")
        out.append("")
    return out


def _md_memory_used(mz: Mapping | None) -> list[str]:
    if not mz or not mz["pairs"]:
        return []
    return ["## Is the memory used? (memory vs zeroed, same seeds)", "",
            f"{mz['identical']} of {mz['pairs']} (task, seed) pairs ran identically with the memory masked "
            "(same steps, same stage completion steps, same outcome)"
            + (": masking the memory changes nothing — this policy does not read its memory bank."
               if mz["identical"] == mz["pairs"] else "."), ""]


def _md_per_arm(overall: Mapping) -> list[str]:
    head = ("| arm | episodes | CSR % | TSR % | serving share of step | sim waited (share of steps) | broker lead "
            "| s per episode |")
    out = ["## Per arm", "", head, "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for arm, o in overall.items():
        share = "–" if o["serving_share_of_step"] is None else f"{100 * o['serving_share_of_step']:.1f}%"
        wait = "–" if o.get("sim_wait_share") is None else f"{100 * o['sim_wait_share']:.1f}%"
        lead = ", ".join(str(x) for x in o.get("lead") or [0])
        out.append(f"| {arm} | {o['episodes']} | {o['csr']:.1f} | {o['tsr']:.1f} | {share} | {wait} | {lead} | "
                   f"{o['episode_wall_s_mean']:.1f} |")
    out.append("")
    return out


def _plot_arm(path: Path, arm: str, cells: Mapping, tasks: Sequence[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ts = [t for t in tasks if t in cells]
    x = np.arange(len(ts))
    fig, ax = plt.subplots(figsize=(max(4.0, 1.3 * len(ts) + 1.5), 3.4), dpi=120)
    for off, metric, color in ((-0.19, "csr", "#4c72b0"), (0.19, "tsr", "#dd8452")):
        vals = np.array([cells[t][metric] for t in ts])
        ci = np.array([cells[t][f"{metric}_ci"] for t in ts], dtype=float)
        err = np.vstack([vals - np.nan_to_num(ci[:, 0], nan=vals), np.nan_to_num(ci[:, 1], nan=vals) - vals])
        ax.bar(x + off, vals, 0.38, yerr=np.clip(err, 0, None), capsize=3, color=color, label=metric.upper())
    ax.set_xticks(x, ts, rotation=15, fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("%")
    ax.set_title(f"arm {arm}: CSR / TSR per task (95% CI; n = {cells[ts[0]]['n'] if ts else 0}/task)", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _choose_videos(records: Sequence[Mapping], origin: Mapping, out_dir: Path, copy: bool) -> dict:
    """First success and first failure (lowest seed with a recorded MP4) per (arm, task)."""
    chosen: dict[tuple[str, str, str], dict] = {}
    for r in sorted(records, key=lambda r: (r["arm"], r["task"], int(r["seed"]))):
        kind = "success" if r["success"] else "failure"
        key = (r["arm"], r["task"], kind)
        if key in chosen or not r.get("video"):
            continue
        src = Path(origin[(r["arm"], r["task"], r["seed"])]) / r["video"]
        if not src.exists():
            continue
        rel = Path("videos") / r["arm"] / f"{r['task']}-first-{kind}.mp4"
        if copy:
            (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, out_dir / rel)
        chosen[key] = {"seed": int(r["seed"]), "path": str(rel if copy else src)}
    return chosen


def write_report(run_dirs: Sequence[Path], out_dir: Path | None = None, videos: bool = True,
                 html: bool = True) -> Path:
    """Write report.md, summary.json, plots/ and videos/, and (``html``) report.html with its rollouts/ and
    memory/ (:mod:`~dynamem.sim_eval.report_html`); returns the path of report.md."""
    run_dirs = [Path(d) for d in run_dirs]
    records, dups, origin = load_records(run_dirs)
    if not records:
        raise ValueError(f"no finished episodes in {', '.join(map(str, run_dirs))}")
    out_dir = Path(out_dir) if out_dir else run_dirs[0] / "report"
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = build_summary(records, *_plan_order(run_dirs))
    plots = {}
    for arm in summary["arms"]:
        rel = Path("plots") / f"{arm}.png"
        _plot_arm(out_dir / rel, arm, summary["cells"][arm], summary["tasks"])
        plots[arm] = str(rel)
    chosen = _choose_videos(records, origin, out_dir, copy=videos)
    md = render_markdown(summary, run_dirs, dups, chosen, plots)
    write_text(out_dir / "report.md", md)
    if html:
        from .report_html import write_html

        write_html(out_dir, summary, records, origin, run_dirs, dups, md, copy_videos=videos)
    js = {k: v for k, v in summary.items()}
    js["videos"] = {f"{a}/{t}/{k}": v for (a, t, k), v in chosen.items()}
    js["duplicates_merged"] = dups
    write_text(out_dir / "summary.json", json.dumps(js, indent=2, default=float))
    return out_dir / "report.md"
