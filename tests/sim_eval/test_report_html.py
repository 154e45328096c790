"""report.html from fixed runs: the DOM (every task, arm and seed; every link resolves to a file), the memory
strips against the recorded videos, old records without videos or anchor steps, and a real headless Chromium
(no console errors, the seed picker switches the videos, the scrubber moves every video together, a screenshot
for docs/figures/report.png when DYNAMEM_DOC_FIGURES=1).

``eval_paired`` is a real two-task run (``dynamem eval --config configs/main.toml --tasks PressButtonN
PutBackBlock --seeds 100-101 --image-size 64 --video paired``) with one episode taken out and an errors log
added, so the page has a lost and a retried episode to show.
"""

from __future__ import annotations

import json
import os
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from dynamem.sim_eval.report import write_report
from dynamem.sim_eval.results import read_run

DATA = Path(__file__).parent / "data"
PAIRED, FIXED = DATA / "eval_paired", DATA / "eval_fixed"
ROOT = Path(__file__).resolve().parents[2]
ARMS = ("memory", "zeroed", "control")


class _Dom(HTMLParser):
    """Every element as (tag, attrs, path of enclosing elements' attrs), enough to query the page."""

    VOID = frozenset({"img", "input", "meta", "link", "br", "source", "path", "rect", "line"})

    def __init__(self):
        super().__init__()
        self.elems: list[tuple[str, dict, tuple]] = []
        self.stack: list[tuple[str, dict]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = {k: (v or "") for k, v in attrs}
        self.elems.append((tag, a, tuple(x[1] for x in self.stack)))
        if tag not in self.VOID:
            self.stack.append((tag, a))

    def handle_startendtag(self, tag, attrs):
        self.elems.append((tag, {k: (v or "") for k, v in attrs}, tuple(x[1] for x in self.stack)))

    def handle_endtag(self, tag):
        for i in range(len(self.stack) - 1, -1, -1):
            if self.stack[i][0] == tag:
                del self.stack[i:]
                break

    def handle_data(self, data):
        self.text.append(data)


def _dom(path: Path) -> _Dom:
    d = _Dom()
    d.feed(path.read_text(encoding="utf-8"))
    return d


def _within(anc: tuple, **want) -> bool:
    return any(all(a.get(k) == v for k, v in want.items()) for a in anc)


def _render(run: Path, out: Path) -> Path:
    write_report([run], out)
    return out / "report.html"


@pytest.fixture(scope="module")
def paired_page(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    here = os.getcwd()
    os.chdir(DATA)  # the run as a user names it (the page shows the run directory as given)
    try:
        return _render(Path(PAIRED.name), out / "r")
    finally:
        os.chdir(here)


def _records(run: Path) -> list[dict]:
    return [r for _, r in read_run(run)]


def test_dom_has_every_task_arm_seed_and_links_resolve(paired_page):
    out = paired_page.parent
    dom = _dom(paired_page)
    recs = _records(PAIRED)
    plan = json.loads((PAIRED / "run.json").read_text())
    sections = [a["data-task"] for t, a, _ in dom.elems if t == "section" and "data-task" in a]
    assert sections == plan["tasks"]
    for task in plan["tasks"]:
        buttons = [a["data-seed"] for t, a, anc in dom.elems
                   if t == "button" and "data-seed" in a and _within(anc, **{"data-task": task})]
        panels = [a["data-seed"] for t, a, anc in dom.elems if t == "div"
                  and "panel" in a.get("class", "").split() and _within(anc, **{"data-task": task})]
        assert buttons == panels == [str(s) for s in plan["seeds"]]
        for seed in plan["seeds"]:
            cols = [a["data-arm"] for t, a, anc in dom.elems
                    if t == "div" and "col" in a.get("class", "").split()
                    and _within(anc, **{"data-task": task}) and _within(anc, **{"data-seed": str(seed)})]
            assert cols == list(ARMS), (task, seed)
            vids = {a["data-arm"]: a["src"] for t, a, anc in dom.elems if t == "video"
                    and _within(anc, **{"data-task": task}) and _within(anc, **{"data-seed": str(seed)})}
            have = {r["arm"] for r in recs if r["task"] == task and r["seed"] == seed and r.get("video")}
            assert set(vids) == have and vids, (task, seed)
            for arm, src in vids.items():
                assert src == f"rollouts/{task}/seed{seed}-{arm}.mp4"
    # the zeroed arm is labelled masked wherever it ran, no other arm is
    masked = {next(x["data-arm"] for x in reversed(anc) if "data-arm" in x) for t, a, anc in dom.elems
              if t == "span" and "masked" in a.get("class", "").split()}
    assert masked == {"zeroed"}
    # every link of the page is a file of the report folder (no network, nothing missing)
    links = [a[k] for t, a, _ in dom.elems for k in ("src", "href") if k in a and not a[k].startswith("#")]
    assert len(links) > 20
    for link in links:
        assert "://" not in link and not link.startswith("/"), link
        assert (out / link).is_file(), link
    imgs = [a["src"] for t, a, _ in dom.elems if t == "img"]
    assert {"plots/arms-csr.png", "plots/arms-tsr.png"} <= set(imgs)
    for src in imgs:
        assert (out / src).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a memory strip under every recorded rollout with memory writes
    strips = {src for src in imgs if src.startswith("memory/")}
    assert strips == {f"memory/{r['task']}/seed{r['seed']}-{r['arm']}.png" for r in recs
                      if r.get("video") and r["memory"].get("anchor_steps")}


def test_run_facts_and_tables(paired_page):
    text = " ".join(" ".join(_dom(paired_page).text).split())
    recs = _records(PAIRED)
    for r in recs:  # backbones and fingerprints from the servers' meta
        assert r["server"]["fingerprint"] in text and r["server"]["memory_encoder"] in text
    assert "retried 1: PressButtonN seed 100 zeroed" in text
    assert "lost 1: PutBackBlock seed 101 control (TransportError: request timed out after 30 s)" in text
    assert "serving share, memory" in text and "of a step" in text
    assert "Three-arm comparison (CSR" in text and "Is the memory used?" in text
    md = (paired_page.parent / "report.md").read_text()
    assert "| PutBackBlock | 75.0 | 100.0 | 100.0 |" in md
    assert "PutBackBlock 75.0 100.0 100.0" in text  # the same table row, as HTML


def test_timeline_marks_stages_fail_and_anchors(paired_page):
    page = paired_page.read_text(encoding="utf-8")
    recs = {(r["task"], r["seed"], r["arm"]): r for r in _records(PAIRED)}
    r = recs[("PressButtonN", 100, "memory")]
    for k, name in enumerate(r["stage_names"]):
        assert f"{name} done at step {r['completion_steps'][k]}" in page
    for s in r["memory"]["anchor_steps"]:
        assert f"memory write at step {s}</title>" in page
    failed = [x for x in recs.values() if not x["success"]]
    assert failed and all(("failed at step" in page) or x["fail_step"] is None for x in failed)


def test_memory_frames_are_the_videos_frames_at_the_anchor_steps(tmp_path):
    import imageio.v2 as imageio
    from dynamem.sim_eval.report_html import _frames_at

    r = next(r for r in _records(PAIRED) if r["arm"] == "memory" and r["task"] == "PutBackBlock")
    steps = r["memory"]["anchor_steps"]
    assert len(steps) >= 4
    got = _frames_at(PAIRED / r["video"], steps)
    reader = imageio.get_reader(PAIRED / r["video"])
    try:
        frames = [np.asarray(f) for f in reader.iter_data()]
    finally:
        reader.close()
    assert len(frames) == r["steps"] + 1  # one frame per step plus the last observation
    assert len(got) == len(steps)
    for s, f in zip(steps, got):
        assert np.array_equal(f, frames[s])


def test_old_records_without_videos_or_anchor_steps_render(tmp_path):
    page = _render(FIXED, tmp_path / "r")
    dom = _dom(page)
    recs = _records(FIXED)
    assert not [1 for t, _, _ in dom.elems if t == "video"]
    text = " ".join(dom.text)
    assert "no video recorded" in text and "memory writes (steps not recorded)" in text
    for task in {r["task"] for r in recs}:
        seeds = [a["data-seed"] for t, a, anc in dom.elems
                 if t == "button" and "data-seed" in a and _within(anc, **{"data-task": task})]
        assert seeds == [str(s) for s in sorted({r["seed"] for r in recs if r["task"] == task})]
    assert (tmp_path / "r" / "report.md").exists()


def test_no_html_when_asked_and_linked_videos(tmp_path):
    write_report([FIXED], tmp_path / "r", html=False)
    assert (tmp_path / "r" / "report.md").exists() and not (tmp_path / "r" / "report.html").exists()
    # --no-videos: the page links the run's own MP4s (relative), and each link still resolves
    page = tmp_path / "v" / "report.html"
    write_report([PAIRED], tmp_path / "v", videos=False)
    srcs = [a["src"] for t, a, _ in _dom(page).elems if t == "video"]
    assert srcs and not (tmp_path / "v" / "rollouts").exists()
    for src in srcs:
        assert not src.startswith("/") and (page.parent / src).is_file()
        assert (page.parent / src).resolve() == (PAIRED / src.split("eval_paired/")[1]).resolve()


# ---------------------------------------------------------------------------------------- the browser
def _browser():
    """A headless Chromium through chromedriver, or the reason there is none."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.options import Options
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        return None, "selenium is not installed (pip install 'dynamem[dev]')"
    chrome = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    driver = shutil.which("chromedriver")
    if not chrome or not driver:
        return None, ("no chromium/chromedriver on PATH (scripts/setup.sh installs them: apt-get install "
                      "chromium chromium-driver)")
    o = Options()
    o.binary_location = chrome
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--hide-scrollbars", "--window-size=1360,1000", "--mute-audio",
              "--autoplay-policy=no-user-gesture-required"):
        o.add_argument(a)
    o.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(driver), options=o), ""


_VIDEOS = "return Array.from(document.querySelectorAll(arguments[0] + ' .panel.on video'))"


def test_browser_seed_picker_sync_and_screenshot(paired_page, tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    drv, why = _browser()
    if drv is None:
        pytest.skip(why)
    try:
        drv.get(paired_page.resolve().as_uri())
        task = "#task-PressButtonN"
        ready = ".map(v => v.readyState >= 1 && !v.error).every(x => x)"
        WebDriverWait(drv, 30).until(
            lambda d: d.execute_script(_VIDEOS + ".length === 3 && " + _VIDEOS[7:] + ready, task))
        srcs = drv.execute_script(_VIDEOS + ".map(v => v.getAttribute('src'))", task)
        assert srcs == [f"rollouts/PressButtonN/seed100-{a}.mp4" for a in ARMS]

        # the seed picker: seed 101's rollouts replace seed 100's, every arm at once
        drv.find_element(By.CSS_SELECTOR, f'{task} .picker button[data-seed="101"]').click()
        srcs = drv.execute_script(_VIDEOS + ".map(v => v.getAttribute('src'))", task)
        assert srcs == [f"rollouts/PressButtonN/seed101-{a}.mp4" for a in ARMS]
        shown = drv.execute_script(f"return Array.from(document.querySelectorAll('{task} .panel'))"
                                   ".map(p => [p.dataset.seed, getComputedStyle(p).display !== 'none'])")
        assert shown == [["100", False], ["101", True]]
        WebDriverWait(drv, 30).until(lambda d: d.execute_script(_VIDEOS + ready, task))

        # the scrubber moves every video and every playhead to the same step
        drv.execute_script(f"var s = document.querySelector('{task} .scrub'); s.value = 40;"
                           "s.dispatchEvent(new Event('input'));")
        WebDriverWait(drv, 30).until(lambda d: d.execute_script(
            _VIDEOS + ".every(v => !v.seeking && Math.abs(v.currentTime - 2.0) < 0.06)", task))
        heads = drv.execute_script(f"return Array.from(document.querySelectorAll('{task} .panel.on "
                                   ".playhead')).map(h => +h.getAttribute('x1'))")
        assert len(heads) == 3 and len({round(h, 3) for h in heads}) == 1 and heads[0] > 1
        assert drv.find_element(By.CSS_SELECTOR, f"{task} .step").text == "step 40"

        # play runs all three videos
        drv.find_element(By.CSS_SELECTOR, f"{task} .play").click()
        WebDriverWait(drv, 30).until(lambda d: d.execute_script(
            _VIDEOS + ".every(v => v.currentTime > 2.1 || v.ended)", task))
        drv.find_element(By.CSS_SELECTOR, f"{task} .play").click()  # pause
        WebDriverWait(drv, 30).until(lambda d: d.execute_script(_VIDEOS + ".every(v => v.paused)", task))

        errors = [e for e in drv.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
        assert not errors, errors

        # the screenshot for the docs: the arms, the run facts and the first task, seed 100 at step 60
        drv.find_element(By.CSS_SELECTOR, f'{task} .picker button[data-seed="100"]').click()
        drv.execute_script(f"var s = document.querySelector('{task} .scrub'); s.value = 60;"
                           "s.dispatchEvent(new Event('input'));")
        WebDriverWait(drv, 30).until(lambda d: d.execute_script(
            _VIDEOS + ".every(v => !v.seeking && v.readyState >= 2)", task))
        bottom = drv.execute_script(f"return Math.ceil(document.querySelector('{task}')"
                                    ".getBoundingClientRect().bottom + window.scrollY) + 12")
        drv.set_window_size(1360, int(bottom) + 140)  # the window's frame takes some of the height
        drv.execute_script("window.scrollTo(0, 0)")
        # DYNAMEM_DOC_FIGURES=1 refreshes the committed docs figure; otherwise the shot stays in the test's folder
        docs = os.environ.get("DYNAMEM_DOC_FIGURES") == "1"
        shot = (ROOT / "docs" / "figures" if docs else tmp_path) / "report.png"
        shot.parent.mkdir(parents=True, exist_ok=True)
        tmp = shot.with_name(".report.part.png")
        assert drv.save_screenshot(str(tmp))
        tmp.replace(shot)
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        drv.quit()


def test_paired_video_mode_and_errors_log(tmp_path):
    from dynamem.sim_eval.rollout import PAIRED_SEEDS, RolloutConfig, paired_seeds
    from dynamem.sim_eval.shard import _note_error

    assert RolloutConfig(video="paired").video == "paired"
    with pytest.raises(ValueError, match="none, first, paired, all"):
        RolloutConfig(video="some")
    assert paired_seeds([9, 3, 5, 1, 7]) == frozenset(sorted([9, 3, 5, 1, 7])[:PAIRED_SEEDS])
    # an errored episode noted by a shard shows as retried once it is recorded, as lost while it is not
    run = tmp_path / "run"
    shutil.copytree(PAIRED, run)
    _note_error(run, 0, 2, "PressButtonN", 101, "memory", "RuntimeError: boom")
    text = " ".join(" ".join(_dom(_render(run, tmp_path / "r")).text).split())
    assert "retried 2: PressButtonN seed 100 zeroed, PressButtonN seed 101 memory" in text
    assert "lost 1: PutBackBlock seed 101 control" in text
