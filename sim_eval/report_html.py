"""report.html: the page of ``dynamem report`` — the arms in one picture, the same seed's rollouts of every
arm side by side, what the memory held, and the run's facts.

One self-contained folder (``RUN/report/``) that opens from disk: no server, no network, no framework. The
page is rendered from ``templates/report.html.j2`` (Jinja2) with a little plain JavaScript (the seed picker
and the synchronised playback); the plots are PNGs from matplotlib. Files it adds next to report.md::

    report.html
    plots/arms-csr.png, plots/arms-tsr.png      every arm side by side per task, 95% interval whiskers
    rollouts/<task>/seed<S>-<arm>.mp4            the recorded rollouts of the seeds the page shows
    memory/<task>/seed<S>-<arm>.png              the anchor lane and the frames stored at the memory writes
                                                 (memory.inspect.plot_anchor_strip; frames from the video)

What a record needs: the outcome fields (always there), ``video`` for a rollout, ``memory.anchor_steps`` for
the anchor lane (older records without it still render: their lane says it was not recorded).
"""

from __future__ import annotations

import html
import json
import math
import os
import re
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from dynamem.atomic import write_text

from .results import read_results

__all__ = ["VIDEO_FPS", "write_html"]

VIDEO_FPS = 20  # rollout.write_video's frame rate: a video's second is VIDEO_FPS control steps
_ARM_COLORS = {"control": "#8c8c8c", "memory": "#2a7fba", "zeroed": "#e07b39"}
_EXTRA_COLORS = ("#55a868", "#8172b2", "#c44e52", "#937860", "#da8bc3")


def _arm_colors(arms: Sequence[str]) -> dict[str, str]:
    extra = iter(_EXTRA_COLORS * 4)
    return {a: _ARM_COLORS.get(a) or next(extra) for a in arms}


def _masked(rec: Mapping) -> bool:
    """Did the policy see a zeroed memory (the zeroed arm, or any arm with ``zero_memory``)?"""
    return bool((rec.get("memory") or {}).get("zeroed") or (rec.get("options") or {}).get("zero_memory"))


# ------------------------------------------------------------------------------------------------- plots
def plot_arms(path: Path, summary: Mapping, metric: str, colors: Mapping[str, str]) -> None:
    """One grouped bar plot: tasks on the x axis, every arm side by side, 95% interval whiskers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arms, tasks, cells = summary["arms"], summary["tasks"], summary["cells"]
    x = np.arange(len(tasks))
    w = 0.8 / max(1, len(arms))
    fig, ax = plt.subplots(figsize=(max(4.5, 1.2 * len(tasks) + 1.5), 2.6), dpi=110)
    for i, arm in enumerate(arms):
        vals, lo, hi = [], [], []
        for t in tasks:
            c = cells.get(arm, {}).get(t)
            v = float("nan") if c is None else c[metric]
            ci = (float("nan"),) * 2 if c is None else tuple(float(z) for z in c[f"{metric}_ci"])
            vals.append(v)
            lo.append(v - ci[0] if not math.isnan(ci[0]) else 0.0)
            hi.append(ci[1] - v if not math.isnan(ci[1]) else 0.0)
        err = np.clip(np.array([lo, hi]), 0, None)
        ax.bar(x + (i - (len(arms) - 1) / 2) * w, vals, w * 0.92, yerr=err, capsize=2.5, color=colors[arm],
               label=arm, error_kw={"elinewidth": 0.8, "ecolor": "#333"})
    ax.set_xticks(x, tasks, fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel(f"{metric.upper()} %")
    ax.spines[["top", "right"]].set_visible(False)
    ax.grid(axis="y", alpha=0.25)
    ax.legend(fontsize=8, ncol=len(arms), loc="upper center", bbox_to_anchor=(0.5, 1.16), frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


# --------------------------------------------------------------------------------------------- timeline
def timeline_svg(rec: Mapping, scale_steps: int, width: int = 320) -> str:
    """The stage timeline of one rollout as inline SVG: the step axis (``scale_steps`` wide, shared by the
    panel so the arms line up), a green tick where each stage completed, a red cross at a fail, black ticks at
    the memory writes, a playhead the page's script moves."""
    h, top, bar = 46, 6, 12
    sx = (width - 2) / max(1, scale_steps)
    steps = int(rec.get("steps") or 0)
    parts = [(f'<svg class="timeline" viewBox="0 0 {width} {h}" width="{width}" height="{h}" '
              f'data-scale="{scale_steps}" role="img" aria-label="stage timeline">'),
             f'<rect x="1" y="{top}" width="{steps * sx:.1f}" height="{bar}" rx="2" class="tl-run"/>']
    names = list(rec.get("stage_names") or [])
    for k, s in enumerate(rec.get("completion_steps") or []):
        if s is None or s < 0:
            continue
        name = names[k] if k < len(names) else f"stage {k + 1}"
        x = 1 + s * sx
        parts.append(f'<g class="tl-stage"><title>{html.escape(name)} done at step {s}</title>'
                     f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{top - 3}" y2="{top + bar + 3}"/>'
                     f'<text x="{x:.1f}" y="{top + bar + 13}">{k + 1}</text></g>')
    fail = rec.get("fail_step")
    if fail is not None and fail >= 0:
        x = 1 + fail * sx
        parts.append(f'<g class="tl-fail"><title>failed at step {fail}</title>'
                     f'<path d="M{x - 4:.1f},{top + 2} l8,8 m0,-8 l-8,8"/></g>')
    anchors = (rec.get("memory") or {}).get("anchor_steps")
    for a in anchors or ():
        x = 1 + a * sx
        parts.append(f'<line class="tl-anchor" x1="{x:.1f}" x2="{x:.1f}" y1="{top + bar + 16}" y2="{h - 1}">'
                     f'<title>memory write at step {a}</title></line>')
    parts.append(f'<line class="playhead" x1="1" x2="1" y1="0" y2="{h}" data-sx="{sx:.5f}"/></svg>')
    return "".join(parts)


# ------------------------------------------------------------------------------------------------ memory
def _frames_at(video: Path, steps: Sequence[int]) -> list[np.ndarray]:
    """The video's frames at the given steps (frame i is the observation of step i), decoded in one pass."""
    import imageio.v2 as imageio

    want = sorted({int(s) for s in steps if s >= 0})
    if not want:
        return []
    out: dict[int, np.ndarray] = {}
    reader = imageio.get_reader(video)
    try:
        for i, frame in enumerate(reader):
            if i in want:
                out[i] = np.asarray(frame)
            if i >= want[-1]:
                break
    finally:
        reader.close()
    return [out[s] for s in want if s in out]


def _memory_png(path: Path, rec: Mapping, video: Path) -> bool:
    """The anchor lane and the stored frames of one recorded rollout; False where it has no anchor steps."""
    from dynamem.memory.inspect import plot_anchor_strip

    steps = (rec.get("memory") or {}).get("anchor_steps")
    if not steps:
        return False
    frames = _frames_at(video, steps)
    kept = [s for s in sorted(set(steps)) if s >= 0][: len(frames)]
    done = [s for s in rec.get("completion_steps") or [] if s is not None and s >= 0]
    path.parent.mkdir(parents=True, exist_ok=True)
    plot_anchor_strip(path, kept, np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8),
                      int(rec.get("steps") or 1), stage_steps=done or None, fail_step=rec.get("fail_step"),
                      title=f"{len(steps)} memory writes", masked=_masked(rec))
    return True


# ------------------------------------------------------------------------------------------ run facts
def _seed_text(seeds: Sequence[int]) -> str:
    """``100-109, 200``: runs of consecutive seeds."""
    s = sorted(int(x) for x in seeds)
    out, i = [], 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        out.append(str(s[i]) if i == j else f"{s[i]}-{s[j]}")
        i = j + 1
    return ", ".join(out)


def _parse_time(text: str | None) -> float | None:
    try:
        return time.mktime(time.strptime(text, "%Y-%m-%dT%H:%M:%SZ")) if text else None
    except (TypeError, ValueError):
        return None


def _by_task(key: tuple) -> tuple:
    """(arm, task, seed) keys in the page's order: task, seed, arm."""
    return (key[1], key[2], key[0])


def run_facts(records: Sequence[Mapping], run_dirs: Sequence[Path], summary: Mapping) -> dict:
    """The plan, the backbones and fingerprints the servers reported, wall time, serving share, episodes
    retried (errored, then recorded) and lost (in the plan, not recorded)."""
    plans = []
    for d in run_dirs:
        p = Path(d) / "run.json"
        if p.exists():
            try:
                plans.append(json.loads(p.read_text()))
            except ValueError:
                continue
    plan = plans[0] if plans else {}
    done = {(r["arm"], r["task"], int(r["seed"])) for r in records}
    planned = {(a["name"], t, int(s)) for m in plans for t in m.get("tasks", []) for s in m.get("seeds", [])
               for a in m.get("arms", [])}
    errors: dict[tuple, str] = {}
    for d in run_dirs:
        for p in sorted((Path(d) / "logs").glob("errors-*.jsonl")):
            try:
                for e in read_results(p):
                    errors[(e["arm"], e["task"], int(e["seed"]))] = str(e.get("error", ""))
            except ValueError:
                continue
    lost = sorted(planned - done, key=_by_task)
    servers: dict[str, dict] = {}
    for r in records:
        sv = r.get("server") or {}
        s = servers.setdefault(r.get("policy") or "?", {"policy": r.get("policy") or "?", "arms": set(),
                                                        "backbone": None, "fingerprint": None,
                                                        "memory_encoder": None, "bank": None})
        s["arms"].add(r["arm"])
        for k in ("backbone", "fingerprint", "memory_encoder"):
            if sv.get(k) and not s.get(k):
                s[k] = sv[k]
        if (r.get("memory") or {}).get("bank") and not s.get("bank"):
            s["bank"] = r["memory"]["bank"]
    for s in servers.values():
        s["arms"] = ", ".join(sorted(s["arms"]))
    ends = [t for t in (_parse_time(r.get("finished_at")) for r in records) if t is not None]
    starts = [t - float(r.get("wall_s") or 0) for r, t in
              ((r, _parse_time(r.get("finished_at"))) for r in records) if t is not None]
    rollout = plan.get("rollout", {})
    return {
        "tasks": plan.get("tasks") or summary["tasks"],
        "seeds": _seed_text(plan.get("seeds") or sorted({int(r["seed"]) for r in records})),
        "arms": plan.get("arms") or [{"name": a, "policy": "", "options": {}} for a in summary["arms"]],
        "rollout": {k: rollout[k] for k in ("image_size", "cameras", "replan", "lead", "horizon", "video")
                    if k in rollout},
        "shards": sorted({str(r["shard"]).split("/")[1] for r in records if r.get("shard")}),
        "servers": list(servers.values()),
        "episodes": len(records),
        "episode_s": sum(float(r.get("wall_s") or 0) for r in records),
        "span_s": (max(ends) - min(starts)) if ends and starts else None,
        "serving": {a: o.get("serving_share_of_step") for a, o in summary["overall"].items()},
        "sim_wait": {a: o.get("sim_wait_share") for a, o in summary["overall"].items()},
        "retried": sorted((k for k in errors if k in done), key=_by_task),
        "lost": [(k, errors.get(k, "")) for k in lost],
    }


# --------------------------------------------------------------------------------------------- markdown
def _inline(text: str) -> str:
    t = html.escape(text)
    t = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", t)
    return re.sub(r"\[([^\]]+)\]\(([^)\s]+)\)", r'<a href="\2">\1</a>', t)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _html_table(head: str, rule: str, rows: Sequence[str]) -> str:
    """A markdown pipe table as HTML; columns whose rule ends in ``:`` are right-aligned."""
    aligns = ["r" if c.endswith(":") else "l" for c in _cells(rule)]

    def row(tag: str, line: str) -> str:
        return "<tr>" + "".join(f'<{tag} class="{aligns[j] if j < len(aligns) else "l"}">{_inline(c)}</{tag}>'
                                for j, c in enumerate(_cells(line))) + "</tr>"

    return ("<table><thead>" + row("th", head) + "</thead><tbody>" + "".join(row("td", r) for r in rows)
            + "</tbody></table>")


def markdown_tables(md: str) -> str:
    """report.md's sections as HTML (headings, paragraphs, pipe tables, lists): the page shows the same
    tables as the markdown, from the same text. Image lines and the top heading are left out."""
    out: list[str] = []
    lines = md.splitlines()
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("| ") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            j = i + 2
            while j < len(lines) and lines[j].startswith("|"):
                j += 1
            out.append(_html_table(lines[i], lines[i + 1], lines[i + 2:j]))
            i = j
            continue
        if ln.startswith(("# ", "![")):
            pass
        elif ln.startswith("## "):
            if ln[3:].strip() != "Plots":
                out.append(f"<h3>{_inline(ln[3:])}</h3>")
        elif ln.startswith("- "):
            items = []
            while i < len(lines) and lines[i].startswith("- "):
                items.append(f"<li>{_inline(lines[i][2:])}</li>")
                i += 1
            out.append("<ul>" + "".join(items) + "</ul>")
            continue
        elif ln.strip():
            out.append(f"<p>{_inline(ln)}</p>")
        i += 1
    return "\n".join(out)


# ------------------------------------------------------------------------------------------------ page
def _task_views(records: Sequence[Mapping], origin: Mapping, summary: Mapping, out_dir: Path,
                copy: bool = True) -> list[dict]:
    """Per task: its seeds (every one in the picker) and, per seed, one panel with a column per arm; ``copy``:
    copy the rollouts into the report (else link the runs' own MP4s)."""
    arms = summary["arms"]
    by = {(r["task"], int(r["seed"]), r["arm"]): r for r in records}
    views = []
    for task in summary["tasks"]:
        seeds = sorted({int(r["seed"]) for r in records if r["task"] == task})
        with_video = {s for s in seeds if any((by.get((task, s, a)) or {}).get("video") for a in arms)}
        panels = []
        for s in seeds:
            recs = [by.get((task, s, a)) for a in arms]
            scale = max([int(r.get("steps") or 0) for r in recs if r] + [1])
            cols = []
            for arm, r in zip(arms, recs):
                if r is None:
                    cols.append({"arm": arm, "missing": True})
                    continue
                col = {"arm": arm, "missing": False, "policy": r.get("policy"), "masked": _masked(r),
                       "success": bool(r["success"]), "csr": float(r["csr"]), "steps": int(r["steps"]),
                       "stages": f"{r['stages_completed']}/{r['num_stages']}", "video": None,
                       "memory_png": None,
                       "anchors": (r.get("memory") or {}).get("anchor_steps"),
                       "writes": (r.get("memory") or {}).get("anchors"),
                       "timeline": timeline_svg(r, scale)}
                src = Path(origin[(arm, task, s)]) / r["video"] if r.get("video") else None
                if s in with_video and src is not None and src.exists():
                    if copy:
                        rel = Path("rollouts") / task / f"seed{s}-{arm}.mp4"
                        (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
                        shutil.copyfile(src, out_dir / rel)
                    else:  # link the run's own file (the folder is then not self-contained)
                        rel = Path(os.path.relpath(src.resolve(), out_dir.resolve()))
                    col["video"] = rel.as_posix()
                    mrel = Path("memory") / task / f"seed{s}-{arm}.png"
                    if _memory_png(out_dir / mrel, r, src):
                        col["memory_png"] = mrel.as_posix()
                cols.append(col)
            outcome = {a: (None if r is None else bool(r["success"])) for a, r in zip(arms, recs)}
            panels.append({"seed": s, "cols": cols, "outcome": outcome, "video": s in with_video})
        first = next((p["seed"] for p in panels if p["video"]), seeds[0] if seeds else None)
        instr = next((r["instruction"] for r in records if r["task"] == task and r.get("instruction")), "")
        views.append({"name": task, "slug": re.sub(r"[^A-Za-z0-9_-]", "_", task), "panels": panels,
                      "first": first, "instruction": instr or ""})
    return views


def write_html(out_dir: Path, summary: Mapping, records: Sequence[Mapping], origin: Mapping,
               run_dirs: Sequence[Path], dups: int, markdown: str, copy_videos: bool = True) -> Path:
    """Render report.html (and its plots, rollouts and memory strips) into ``out_dir``; returns its path.
    ``copy_videos=False`` links the runs' own MP4s instead of copying them into ``rollouts/``."""
    try:
        import jinja2
    except ImportError as exc:  # pragma: no cover - jinja2 is in the sim extra
        raise ImportError("report.html needs jinja2: pip install 'dynamem[sim]'") from exc
    out_dir = Path(out_dir)
    colors = _arm_colors(summary["arms"])
    plots = {}
    for metric in ("csr", "tsr"):
        rel = Path("plots") / f"arms-{metric}.png"
        plot_arms(out_dir / rel, summary, metric, colors)
        plots[metric] = rel.as_posix()
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(Path(__file__).parent / "templates"),
                             autoescape=jinja2.select_autoescape(["html", "j2"]),
                             undefined=jinja2.StrictUndefined)
    page = env.get_template("report.html.j2").render(
        summary=summary, tasks=_task_views(records, origin, summary, out_dir, copy_videos), colors=colors,
        plots=plots,
        facts=run_facts(records, run_dirs, summary), tables=markdown_tables(markdown), dups=dups,
        runs=[str(d) for d in run_dirs], fps=VIDEO_FPS,
        generated=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    return write_text(out_dir / "report.html", page)
