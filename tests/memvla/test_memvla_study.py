"""``dynamem study``: the config is typed and refuses what would make the study wrong (evaluation seeds inside
the demo seeds, unknown tasks or banks), the eval config it writes is one `dynamem eval` accepts as is, and
(slow) the whole chain runs on real robosuite demos through real servers and writes the study table."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "memvla"   # the shipped memvla files


def test_study_config_refuses_what_would_make_the_study_wrong(tmp_path):
    from dynamem.memvla.study import StudyConfig, load_study_config

    from dynamem.config import ConfigError

    with pytest.raises(ValueError, match="overlap the demo seeds"):
        StudyConfig(eval_seeds="0-49", demo_seed_start=40)
    with pytest.raises(ValueError, match="unknown task"):
        StudyConfig(tasks=("PickPlase",))
    with pytest.raises(ValueError, match="unknown bank"):
        StudyConfig(banks=("ring",))
    with pytest.raises(ValueError, match="aux_task > 0"):
        StudyConfig(inject="belief")                          # its memory heads would learn nothing
    with pytest.raises(ValueError, match="aux_progress and aux_past"):
        StudyConfig(inject="belief", aux_task=1.0, aux_stage=1.0)   # the default aux_progress 0.5 does nothing
    with pytest.raises(ValueError, match="inject must be"):
        StudyConfig(inject="prefix")
    with pytest.raises(ValueError, match="jobs, collect_workers and eval_shards"):
        StudyConfig(jobs=0)
    f = tmp_path / "s.toml"
    f.write_text('[study]\nsteps = 7\ntasks = ["PickPlace", "BinFill"]\nstpes = 3\n')
    with pytest.raises(ConfigError, match="did you mean 'steps'"):
        load_study_config(f)
    f.write_text('[study]\nsteps = 7\ntasks = ["PickPlace", "BinFill"]\n')
    ns = argparse.Namespace(steps=9, tasks=None)
    cfg = load_study_config(f, ns)
    assert cfg.steps == 9 and cfg.tasks == ("PickPlace", "BinFill")      # a flag wins over the file


_CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize("name", sorted(str(p.relative_to(_CONFIGS)) for p in
                                        [*_CONFIGS.glob("study*.toml"), *_CONFIGS.glob("recipes/*.toml")]))
def test_the_shipped_study_configs_load(name):
    """The model card's study commands (``dynamem study --config configs/NAME``) start: every key is known and
    every check of StudyConfig passes."""
    from dynamem.memvla.study import load_study_config

    cfg = load_study_config(Path(__file__).resolve().parents[2] / "configs" / name)
    assert cfg.tasks and cfg.banks
    if name.startswith("study_banks"):
        assert cfg.share_across_banks and len(cfg.banks) > 1


@pytest.mark.parametrize("recipe,files", [("five_task", "five_task")])
def test_the_recipes_train_the_shipped_files(recipe, files, tmp_path):
    """``configs/recipes/RECIPE.toml``'s final arms are trained by exactly the ``dynamem train`` config stored in
    the shipped files (every training key but the paths and display; a key added since is at its default), on
    its tasks' demos (+ DAgger episodes where the recipe has a round), in the same order."""
    from dataclasses import fields

    from dynamem.memvla.cli import train_config
    from dynamem.memvla.study import Study, load_study_config
    from dynamem.memvla.train import TrainConfig
    from safetensors import safe_open

    from dynamem.cli import build_parser

    root = Path(__file__).resolve().parents[2]
    cfg = load_study_config(root / "configs" / "recipes" / f"{recipe}.toml")
    st = Study(cfg, log=lambda *_: None)
    rounds = cfg.dagger_rounds if cfg.dagger_episodes else 0
    for arm in ("memory", "control"):
        ours = train_config(build_parser().parse_args(st._train_args("dynamem", arm, tmp_path / arm, rounds)))
        with safe_open(str(root / "checkpoints" / "memvla" / f"{files}.{arm}.safetensors"), "pt") as f:
            stored = json.loads(f.metadata()["train_config"])
        mine = ours.to_dict()
        # paths and display; frames_cache names a folder under out (the same weights bit for bit either way)
        skip = {"demos", "caches", "out", "progress", "log_every", "checkpoint_every", "threads", "frames_cache"}
        assert {k: v for k, v in stored.items() if k not in skip} == \
            {k: mine[k] for k in stored if k not in skip}
        assert bool(stored.get("frames_cache")) == bool(mine["frames_cache"])
        later = {f.name: f.default for f in fields(TrainConfig) if f.name not in stored}
        assert all(mine[k] == d for k, d in later.items())     # added since the file was trained: at their defaults
        assert _stems(ours.demos) == _stems(stored["demos"])


def test_study_frames_cache_gives_both_arms_one_shared_folder(tmp_path):
    """``frames_cache = true``: both final arms' ``dynamem train`` read their frames from OUT/frames (one folder,
    so the two arms map the same files); off, neither gets the flag. configs/study_five.toml turns it on."""
    from dynamem.memvla.cli import train_config
    from dynamem.memvla.study import Study, StudyConfig, load_study_config

    from dynamem.cli import build_parser

    out = tmp_path / "s"
    for on in (True, False):
        st = Study(StudyConfig(out=str(out), tasks=("PickPlace",), frames_cache=on), log=lambda *_: None)
        got = {train_config(build_parser().parse_args(st._train_args("dynamem", arm, out / arm, 0))).frames_cache
               for arm in ("memory", "control")}
        assert got == ({str(out / "frames")} if on else {""})
    root = Path(__file__).resolve().parents[2]
    assert load_study_config(root / "configs" / "study_five.toml").frames_cache


def test_study_removes_its_frames_folder_once_the_final_arms_are_trained(tmp_path):
    """OUT/frames holds GBs that only training reads: the study removes it after the stage that trains the final
    arms (train without DAgger, dagger with it) has run, and keeps it where that stage did not run, where
    ``keep_frames = true``, or where frames_cache is off (the folder is then not the study's)."""
    from dynamem.memvla.study import Study, StudyConfig

    def after(**kw) -> bool:
        out = tmp_path / str(len(list(tmp_path.iterdir())))
        (out / "frames").mkdir(parents=True)
        (out / "frames" / "PickPlace-ab12-64px.npy").write_bytes(b"x" * 4096)
        logged: list[str] = []
        Study(StudyConfig(out=str(out), tasks=("PickPlace",), **kw), log=logged.append).drop_frames()
        gone = not (out / "frames").exists()
        assert gone == any("frames: removed" in m for m in logged)
        return gone

    assert after(frames_cache=True)
    assert after(frames_cache=True, dagger_episodes=2, stages=("dagger", "eval"))
    assert not after(frames_cache=True, dagger_episodes=2, stages=("train", "eval"))   # final arms not trained yet
    assert not after(frames_cache=True, stages=("eval", "report"))
    assert not after(frames_cache=True, keep_frames=True)
    assert not after(frames_cache=False)
    # a frames folder linked to another disk is the user's: the link and what it points at stay
    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "frames").mkdir(parents=True)
    out = tmp_path / "linked"
    out.mkdir()
    (out / "frames").symlink_to(elsewhere / "frames")
    logged: list[str] = []
    Study(StudyConfig(out=str(out), tasks=("PickPlace",), frames_cache=True), log=logged.append).drop_frames()
    assert (out / "frames").is_symlink() and (elsewhere / "frames").is_dir() and any("not removed" in m
                                                                                  for m in logged)


def test_study_run_drops_the_frames_after_training_and_before_eval(tmp_path):
    """In :meth:`Study.run` the frames go after the training stages and before the evaluation, and a training
    stage that fails leaves them (the study stops there; a re-run resumes the training on them)."""
    from dynamem.memvla.study import Study, StudyConfig

    def run(fail: bool) -> tuple[list[str], bool]:
        out = tmp_path / ("fail" if fail else "ok")
        (out / "frames").mkdir(parents=True)
        st = Study(StudyConfig(out=str(out), tasks=("PickPlace",), frames_cache=True), log=lambda *_: None)
        order: list[str] = []
        for name in ("collect", "relabel", "caches", "dagger", "evaluate", "report"):
            setattr(st, name, lambda name=name: order.append(name))

        def train():
            order.append("train")
            if fail:
                raise RuntimeError("training failed")
        st.train = train
        if fail:
            with pytest.raises(RuntimeError, match="training failed"):
                st.run()
        else:
            st.run()
        return order, (out / "frames").exists()

    order, kept = run(fail=False)
    assert order == ["collect", "relabel", "caches", "train", "dagger", "evaluate", "report"] and not kept
    order, kept = run(fail=True)
    assert order == ["collect", "relabel", "caches", "train"] and kept


def _stems(paths) -> list[tuple[bool, str]]:
    """(a DAgger file?, task) per demo file: ``runs/x/demos/T.h5`` or ``.../dagger/BANK/T.h5``."""
    return [(Path(p).parent.parent.name == "dagger", Path(p).stem) for p in paths]


def test_study_writes_an_eval_config_that_dynamem_eval_accepts(tmp_path):
    from dynamem.memvla.study import Study, StudyConfig
    from dynamem.sim_eval.eval_cli import eval_config

    st = Study(StudyConfig(out=str(tmp_path / "s"), tasks=("PickPlace", "ReopenDrawer"), eval_seeds="0-4"))
    path = st.eval_config("dynamem")
    cfg = eval_config(argparse.Namespace(config=path))
    assert cfg.tasks == ("PickPlace", "ReopenDrawer") and cfg.episodes_per_task == 5
    assert cfg.arms == ("memory", "zeroed", "control=memvla-control") and cfg.policy == "memvla"
    names = {s.name: s for s in cfg.serve}
    assert set(names) == {"memvla", "memvla-control"}
    assert names["memvla"].args["checkpoint"].endswith("train/dynamem/memory/model.safetensors")
    assert names["memvla-control"].args["checkpoint"].endswith("train/dynamem/control/model.safetensors")
    assert "--memory" in names["memvla"].flags and "dynamem" in names["memvla"].flags


def test_task_options_reach_collection_dagger_and_evaluation(tmp_path, monkeypatch):
    """``[study.task_options.BinFill] spares = 2`` (the layout before 2026-12-23) reaches `dynamem collect`, the
    DAgger rollouts and the eval config, each as its own parser reads it; options for a task the study does not
    run, or that are not a table, are refused. The commands are recorded, not run."""
    from dynamem.memvla import dagger as dagger_mod
    from dynamem.memvla.study import Study, load_study_config
    from dynamem.sim_eval.eval_cli import eval_config

    from dynamem.cli import build_parser
    from dynamem.config import ConfigError

    f = tmp_path / "s.toml"
    f.write_text(f'[study]\nout = "{tmp_path / "s"}"\ntasks = ["BinFill", "ReopenDrawer"]\ndagger_episodes = 2\n'
                 '[study.task_options.BinFill]\nspares = 2\n')
    cfg = load_study_config(f)
    assert cfg.task_options == {"BinFill": {"spares": 2}}
    st = Study(cfg, log=lambda *_: None)
    ran: list[tuple] = []
    monkeypatch.setattr(st, "_run", lambda *a: ran.append(a))
    st.collect()
    (bf,) = [a for a in ran if a[1] == "BinFill"]
    ns = build_parser().parse_args(list(bf))
    assert ns.task_arg == ["spares=2"]
    (rd,) = [a for a in ran if a[1] == "ReopenDrawer"]
    assert build_parser().parse_args(list(rd)).task_arg == []
    jobs: list = []
    monkeypatch.setattr(st, "_parallel", lambda js: jobs.extend(js))
    monkeypatch.setattr(st, "_dagger_caches", lambda *a: None)
    monkeypatch.setattr("dynamem.memvla.relabel.is_relabelled", lambda p: True)
    st._dagger_round("dynamem", 1, tmp_path / "r0.safetensors")
    seen = {}
    monkeypatch.setattr(dagger_mod, "run_dagger", lambda *a, **k: seen.update(k) or {})
    (job,) = [j for j in jobs if "BinFill" in j[0]]
    assert dagger_mod.main(job[1][3:]) == 0 and seen["task_kwargs"] == {"spares": 2}
    ev = eval_config(argparse.Namespace(config=st.eval_config("dynamem")))
    assert ev.task_options == {"BinFill": {"spares": 2}}
    for text, msg in (('[study.task_options.PickPlace]\nx = 1\n', "does not run"),
                      ('[study]\ntask_options = {BinFill = 2}\n', "table of tables")):
        f.write_text('[study]\ntasks = ["BinFill"]\n' + text if text.startswith("[study.") else
                     text.replace("[study]\n", '[study]\ntasks = ["BinFill"]\n'))
        with pytest.raises(ConfigError, match=msg):
            load_study_config(f)


def test_study_collects_the_agent_view_alone_and_resumes_a_file_with_the_cameras_it_began_with(tmp_path,
                                                                                               monkeypatch):
    """The demo collection renders only what memvla, the cache and the frames read (``collect_cameras``, the
    agent view by default); a demo file begun with both cameras (a study from before the option) goes on with
    both, since ``dynamem collect`` refuses to append other options to a file; a camera list without the agent
    view, or with an unknown camera, is refused."""
    import h5py
    from dynamem.memvla.study import Study, StudyConfig, collected_cameras, load_study_config

    from dynamem.cli import build_parser

    with pytest.raises(ValueError, match="collect_cameras must hold 'agentview'"):
        StudyConfig(collect_cameras=("robot0_eye_in_hand",))
    with pytest.raises(ValueError, match="collect_cameras must hold 'agentview'"):
        StudyConfig(collect_cameras=("agentview", "frontview"))
    with pytest.raises(ValueError, match="each once"):
        StudyConfig(collect_cameras=("agentview", "agentview"))
    assert StudyConfig(collect_cameras=["agentview"]).collect_cameras == ("agentview",)   # type: ignore[arg-type]
    toml = tmp_path / "c.toml"
    toml.write_text('[study]\ncollect_cameras = "agentview"\n')           # one name, not its letters
    assert load_study_config(toml).collect_cameras == ("agentview",)
    toml.write_text('[study]\ncollect_cameras = ["agentview", "robot0_eye_in_hand"]\n')
    assert load_study_config(toml).collect_cameras == ("agentview", "robot0_eye_in_hand")
    assert load_study_config(toml, argparse.Namespace(collect_cameras=["agentview"])).collect_cameras == \
        ("agentview",)                                                       # the flag wins over the file
    cfg = StudyConfig(out=str(tmp_path / "s"), tasks=("PickPlace", "BinFill"))
    st = Study(cfg, log=lambda *_: None)
    ran: list[tuple] = []
    monkeypatch.setattr(st, "_run", lambda *a: ran.append(a))
    st.collect()
    assert [build_parser().parse_args(list(a)).cameras for a in ran] == [["agentview"], ["agentview"]]
    old = st.demo("BinFill")
    old.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(old, "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps(
            {"env_name": "BinFill", "type": "dynamem.sim_eval",
             "env_kwargs": {"image_size": 128, "cameras": ["agentview", "robot0_eye_in_hand"]}})
    assert collected_cameras(old) == ("agentview", "robot0_eye_in_hand")
    assert collected_cameras(st.demo("PickPlace")) is None
    torn = tmp_path / "torn.h5"
    torn.write_bytes(b"")                 # not HDF5 (yet): left to `dynamem collect` to report, not a traceback
    assert collected_cameras(torn) is None
    ran.clear()
    st.collect()
    cams = {a[1]: build_parser().parse_args(list(a)).cameras for a in ran}
    assert cams == {"PickPlace": ["agentview"], "BinFill": ["agentview", "robot0_eye_in_hand"]}


def test_study_passes_its_training_switches_to_dynamem_train(tmp_path):
    """``prev_action``, ``prev_action_dropout``, ``head_prev_action``, ``balance_tasks`` and ``action_head`` reach the training
    command the study runs, as ``dynamem train`` parses it."""
    from dynamem.memvla.study import Study, StudyConfig

    from dynamem.cli import build_parser

    kw = {"out": str(tmp_path), "inject": "belief", "aux_task": 1.0, "aux_stage": 1.0, "aux_progress": 0.0}
    for on in (True, False):
        st = Study(StudyConfig(prev_action=on, **kw), log=lambda *_: None)
        ns = build_parser().parse_args(st._train_args("dynamem", "memory", tmp_path / "m", rounds=1))
        assert ns.no_prev_action is (not on)
    for p in (0.0, 0.5):
        st = Study(StudyConfig(prev_action_dropout=p, **kw), log=lambda *_: None)
        ns = build_parser().parse_args(st._train_args("dynamem", "memory", tmp_path / "m", rounds=1))
        assert ns.prev_action_dropout == p
    for on in (True, False):
        st = Study(StudyConfig(head_scene=True, head_prev_action=on, **kw), log=lambda *_: None)
        ns = build_parser().parse_args(st._train_args("dynamem", "memory", tmp_path / "m", rounds=1))
        assert ns.head_scene and ns.head_prev_action is on
    for on in (True, False):
        st = Study(StudyConfig(balance_tasks=on, **kw), log=lambda *_: None)
        ns = build_parser().parse_args(st._train_args("dynamem", "memory", tmp_path / "m", rounds=1))
        assert ns.balance_tasks is on
    for head in ("regression", "flow"):
        st = Study(StudyConfig(action_head=head, **kw), log=lambda *_: None)
        ns = build_parser().parse_args(st._train_args("dynamem", "memory", tmp_path / "m", rounds=1))
        assert ns.action_head == head
    with pytest.raises(ValueError, match="action_head must be one of"):
        StudyConfig(action_head="diffusion", **kw)


def test_study_dagger_rounds_chain_their_policies_data_and_seeds(tmp_path, monkeypatch):
    """``dagger_rounds = 2``: round 1 rolls out round 0 on seeds 2000-2004, round 2 rolls out round 1 (trained on
    the demos + round 1) on 2005-2009, and the final arms train on the demos + both rounds; a round whose seeds
    would reach the evaluation seeds is refused. The commands are recorded, not run."""
    from dynamem.memvla.study import Study, StudyConfig

    from dynamem.cli import build_parser

    cfg = StudyConfig(out=str(tmp_path), tasks=("PickPlace", "BinFill"), dagger_episodes=5, dagger_rounds=2,
                      jobs=1)
    st = Study(cfg, log=lambda *_: None)
    trained: list[list[str]] = []
    rolled: list[list[str]] = []
    st._run = lambda *args: trained.append(list(args)) if args[0] == "train" else None
    st._train_arm = lambda bank, arm, out, rounds: trained.append(st._train_args(bank, arm, out, rounds))
    st._parallel = _recording_jobs(st, trained, rolled)
    monkeypatch.setattr("dynamem.memvla.relabel.is_relabelled", lambda path: True)
    st.dagger()

    assert [_opt(a, "--seed-start") for a in rolled] == [["2000"], ["2000"], ["2005"], ["2005"]]
    assert {_opt(a, "--checkpoint")[0].split("/train/dynamem/")[1] for a in rolled[:2]} == {"round0/model.safetensors"}
    assert {_opt(a, "--checkpoint")[0].split("/train/dynamem/")[1] for a in rolled[2:]} == {"round1/model.safetensors"}
    assert all("/round2/" in _opt(a, "-o")[0] for a in rolled[2:])
    round1, *final = (build_parser().parse_args(a) for a in trained)
    assert round1.out.endswith("round1") and len(round1.demos) == 2 * 2       # demos + round 1, per task
    assert sorted(f.out.rsplit("/", 1)[1] for f in final) == ["control", "memory"]
    assert all(len(f.demos) == 2 * 3 and len(set(f.cache)) == 2 * 3 for f in final)
    with pytest.raises(ValueError, match="2 round"):
        StudyConfig(dagger_episodes=5, dagger_rounds=2, dagger_seed_start=0, eval_seeds="9", demo_seed_start=1000)


def test_study_runs_its_jobs_side_by_side_and_names_the_log_of_a_failure(tmp_path):
    """The DAgger rollouts and the two arms' training run as ``jobs`` processes at once: each of two jobs waits
    (up to 60 s) for the other to have started, which only overlapping jobs can both see; a failing job raises with
    its log, and the jobs queued behind it do not start."""
    import time

    from dynamem.memvla.study import Study, StudyConfig

    st = Study(StudyConfig(out=str(tmp_path), jobs=2), log=lambda *_: None)
    meet = ("import pathlib, sys, time; d, me, other = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3]; "
            "(d / me).touch(); t0 = time.time()\n"
            "while not (d / other).exists() and time.time() - t0 < 60: time.sleep(0.05)\n"
            "print('met' if (d / other).exists() else 'alone')")
    st._parallel([(f"job {i}", [sys.executable, "-c", meet, str(tmp_path), f"up{i}", f"up{1 - i}"],
                   tmp_path / f"{i}.log") for i in range(2)])
    assert [(tmp_path / f"{i}.log").read_text().split() for i in range(2)] == [["met"], ["met"]]   # at once

    one = Study(StudyConfig(out=str(tmp_path), jobs=1), log=lambda *_: None)
    bad = [sys.executable, "-c", "import sys; print('no checkpoint at X'); sys.exit(3)"]
    late = tmp_path / "late.log"
    t0 = time.time()
    with pytest.raises(RuntimeError, match=r"exited with 3 .*bad\.log: no checkpoint at X"):
        one._parallel([("bad", bad, tmp_path / "bad.log"), ("late", [sys.executable, "-c", "pass"], late)])
    assert not late.exists() and time.time() - t0 < 30                 # the queued job never started
    # a child stopped by a signal or by Ctrl-C has nothing of its own to fix, and the error says so
    for code, how in (("import sys; sys.exit(130)", r"was interrupted \(Ctrl-C\)"),      # a dynamem verb after Ctrl-C
                      ("import os, signal; os.kill(os.getpid(), signal.SIGKILL)", "was stopped by SIGKILL")):
        with pytest.raises(RuntimeError, match=how + r" \(its output: .*\); re-run the study \(it resumes\)$"):
            one._parallel([("sig", [sys.executable, "-c", code], tmp_path / "sig.log")])


@pytest.mark.slow
def test_study_end_to_end_on_real_demos(tmp_path):
    out = tmp_path / "study"
    cmd = [sys.executable, "-m", "dynamem.cli", "study", "--out", str(out), "--tasks", "PickPlace",
           "--demos-per-task", "2", "--steps", "4", "--batch-size", "4", "--dim", "32", "--eval-seeds", "0-1",
           "--eval-shards", "1", "--collect-workers", "1", "--image-size", "64", "--video", "none",
           "--horizon", "40", "--dagger-episodes", "1"]
    env = {**os.environ, "MUJOCO_GL": "egl"}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    table = json.loads((out / "study.json").read_text())
    rows = table["banks"]["dynamem"]
    assert set(rows) == {"memory", "zeroed", "control"}
    assert all(rows[a]["PickPlace"]["n"] == 2 for a in rows)
    plan = json.loads((out / "eval" / "dynamem" / "run.json").read_text())
    assert plan["rollout"]["image_size"] == 64
    assert "| dynamem | memory |" in (out / "study.md").read_text()
    assert (out / "eval" / "dynamem" / "report" / "report.md").exists()
    # the DAgger round: round 0's memory arm, one labelled rollout per task, the final arms trained on both
    assert (out / "train" / "dynamem" / "round0" / "model.safetensors").exists()
    assert (out / "dagger" / "dynamem" / "PickPlace.h5").exists() and (out / "cache" / "dynamem" / "dagger-PickPlace.h5").exists()
    run = json.loads((out / "train" / "dynamem" / "memory" / "run.json").read_text())
    assert run["episodes"] == 3                                # 2 demos + 1 DAgger episode
    import h5py  # the collection rendered the agent view alone

    with h5py.File(out / "demos" / "PickPlace.h5", "r") as f:
        assert all("observation/image" in g["obs"] and "observation/wrist_image" not in g["obs"]
                   for g in f["data"].values())
    # re-running resumes: nothing is collected, trained or evaluated again
    r2 = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, check=False)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert json.loads((out / "study.json").read_text()) == table
    assert "nothing to do" in r2.stdout                         # round 0, then the final arms: no data loaded
    assert all((out / "train" / "dynamem" / f"{arm}.log").read_text().count("nothing to do") == 1
               for arm in ("memory", "control"))
    # more evaluation seeds: the same study widens its eval folder; only the new seed's episodes run
    r3 = subprocess.run([*cmd[:cmd.index("--eval-seeds")], "--eval-seeds", "0-2",
                         *cmd[cmd.index("--eval-seeds") + 2:]], capture_output=True, text=True, timeout=900,
                        env=env, check=False)
    assert r3.returncode == 0, r3.stderr[-3000:]
    wide = json.loads((out / "study.json").read_text())["banks"]["dynamem"]
    assert all(wide[a]["PickPlace"]["n"] == 3 for a in wide)
    recs = [json.loads(x) for f in sorted((out / "eval" / "dynamem" / "results").glob("*.jsonl"))
            for x in f.read_text().splitlines() if x.strip()]
    assert sorted((r["arm"], r["seed"]) for r in recs) == sorted((a, s) for a in wide for s in (0, 1, 2))


def test_sigterm_to_the_study_stops_its_children(tmp_path):
    """``kill`` of the study process (SIGTERM, as a scheduler's preemption sends) terminates the processes it
    runs, one at a time (``_run``) or side by side (``_parallel``), instead of leaving them orphaned."""
    import signal
    import time

    driver = tmp_path / "driver.py"
    driver.write_text(
        "import sys, pathlib\n"
        "from dynamem.lifetime import sigterm_exits\n"
        "from dynamem.memvla import study as S\n"
        "_on = sigterm_exits(); _on.__enter__()     # kept referenced: collected, it would restore the default\n"
        "d = pathlib.Path(sys.argv[2])\n"
        "child = [sys.executable, '-c', 'import os, sys, time; open(sys.argv[1], \"w\").write(str(os.getpid()));"
        " time.sleep(120)']\n"
        "st = S.Study(S.StudyConfig(out=str(d), jobs=2), log=lambda *_: None)\n"
        "if sys.argv[1] == 'parallel':\n"
        "    st._parallel([(f'j{i}', [*child, str(d / f'pid{i}')], d / f'j{i}.log') for i in range(2)])\n"
        "else:\n"
        "    import subprocess\n"
        "    S.subprocess.Popen = lambda cmd, _P=subprocess.Popen: _P([*child, str(d / 'pid0')])\n"
        "    st._run('collect')\n")
    for mode, n in (("parallel", 2), ("one", 1)):
        d = tmp_path / mode
        d.mkdir()
        proc = subprocess.Popen([sys.executable, str(driver), mode, str(d)])
        pids_files = [d / f"pid{i}" for i in range(n)]
        t0 = time.time()
        while not all(f.exists() and f.read_text() for f in pids_files) and time.time() - t0 < 60:
            time.sleep(0.1)
        pids = [int(f.read_text()) for f in pids_files]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 128 + signal.SIGTERM
        for pid in pids:                                    # each child is gone (reaped by the study), not orphaned
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)


def test_a_dagger_round_is_refused_before_its_rollouts_when_another_expert_wrote_the_demos(tmp_path, monkeypatch):
    """DAgger labels with today's expert: demos written by another one (PickPlace's before 45d11f2, offset 0) are
    refused before anything is rolled out, naming the file; demos of today's expert roll out. The commands are
    recorded, not run."""
    import h5py
    from dynamem.sim_eval.collect import expert_info

    st, ckpt, trained, rolled = _pickplace_round0_study(tmp_path)
    st._parallel = _recording_jobs(st, trained, rolled)
    demo = st.demo("PickPlace")
    demo.parent.mkdir(parents=True)
    old = {"class": "PickPlaceExpert", "yaw_offset": 0.0}
    assert expert_info("PickPlace") != old
    for record in (old, None):          # recorded, and unrecorded (= the expert of its time)
        with h5py.File(demo, "w") as f:
            g = f.create_group("data")
            if record is not None:
                g.attrs["expert"] = json.dumps(record)
        with pytest.raises(ValueError, match=f"{demo} was written by the PickPlace expert .* DAgger round 1"):
            st.dagger()
        assert rolled == [] and trained == []
    with h5py.File(demo, "a") as f:
        f["data"].attrs["expert"] = json.dumps(expert_info("PickPlace"))
    monkeypatch.setattr("dynamem.memvla.relabel.is_relabelled", lambda path: True)
    st._dagger_round("dynamem", 1, ckpt)
    assert len(rolled) == 1


def test_the_study_log_books_the_final_arms_training_to_train_not_dagger(tmp_path, monkeypatch):
    """The DAgger stage trains the final arms after its rollouts: ``study.log`` and the summary book that time to
    ``train``, and the ``dagger`` line holds the rollouts alone."""
    import time

    from dynamem.sim_eval.collect import expert_info

    expert_info("PickPlace")    # the DAgger stage's expert check imports the sim: not inside the timed stage
    st, _, trained, rolled = _pickplace_round0_study(tmp_path)
    record = _recording_jobs(st, trained, rolled)

    def parallel(jobs):
        record(jobs)
        if jobs and jobs[0][1][2] == "dynamem.cli":
            time.sleep(0.5)             # the final arms' training

    st._parallel = parallel
    monkeypatch.setattr("dynamem.memvla.relabel.is_relabelled", lambda path: True)
    st.out.mkdir(parents=True)
    st._stage("train", st.train)
    st._stage("dagger", st.dagger)
    lines = [json.loads(x) for x in (st.out / "study.log").read_text().splitlines()]
    booked = {x["stage"]: x["wall_s"] for x in lines if x["stage"] in ("dagger",)}
    train = sum(x["wall_s"] for x in lines if x["stage"] == "train")
    assert len(rolled) == 1 and len(trained) == 2
    assert train >= 0.5 and booked["dagger"] < 0.5
    assert st.timings["train"] >= 0.5 and st.timings["dagger"] < 0.5


def _model_for(path: Path, *tasks: str, only: tuple[str, ...] = ()) -> Path:
    """A memvla checkpoint at ``path`` that knows only ``tasks``' prompts (or only the prompts ``only``), with the
    shipped five-task model's network shape and fresh weights: what a study's checks of ``dagger_round0`` read
    are its prompts and wire format."""
    from dynamem.memvla.checkpoint import read_config, save_checkpoint
    from dynamem.memvla.model import MemVLANet
    from dynamem.sim_eval.tasks import get_task_class

    cfg = read_config(SHIPPED / "five_task.memory.safetensors")
    prompts = tuple(p for p in cfg.prompts
                    if ((p in only) if only else any(p in get_task_class(t).instructions() for t in tasks)))
    assert prompts and set(only) <= set(prompts), (tasks, only)
    torch.manual_seed(0)
    save_checkpoint(path, MemVLANet(replace(cfg, prompts=prompts)))
    return path


def _pickplace_round0_study(tmp_path):
    """A PickPlace study with one DAgger round rolled out by a given round-0 file (a checkpoint that knows the
    PickPlace and PutBackBlock prompts: the study reads them), its commands not run: (study, that file, the trainings' and the rollouts'
    argv lists to record into)."""
    from dynamem.memvla.study import Study, StudyConfig

    ckpt = _model_for(tmp_path / "r0.safetensors", "PickPlace", "PutBackBlock")
    cfg = StudyConfig(out=str(tmp_path / "s"), tasks=("PickPlace",), dagger_episodes=2, jobs=1,
                      dagger_round0=str(ckpt))
    st = Study(cfg, log=lambda *_: None)
    st._run = lambda *args: None
    return st, ckpt, [], []


def _recording_jobs(st, trained: list, rolled: list):
    """A stand-in for ``Study._parallel`` that records the commands instead of running them: a training's argv
    goes to ``trained``; a rollout's to ``rolled``, and its episodes file and that round's cache appear (empty),
    as a finished rollout leaves them."""
    def parallel(jobs):
        for _, argv, _ in jobs:
            if argv[2] == "dynamem.cli":
                trained.append(argv[3:])
                continue
            rolled.append(argv[3:])
            out = Path(argv[argv.index("-o") + 1])
            out.parent.mkdir(parents=True, exist_ok=True)
            out.touch()
            rnd = 1 if out.parent.name == "dynamem" else int(out.parent.name[5:])
            cache = st.dagger_cache("dynamem", out.stem, rnd)
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.touch()
    return parallel


def _opt(argv: list[str], name: str) -> list[str]:
    return [argv[i + 1] for i, a in enumerate(argv) if a == name]


def test_study_rolls_out_a_given_round0_instead_of_training_one(tmp_path):
    """``dagger_round0 = CKPT`` (a finished study's demos-alone memory arm): the train stage trains nothing, round 1
    rolls that checkpoint out, the final arms still train; a missing file and a config it cannot apply to are
    refused."""
    from dynamem.memvla.study import Study, StudyConfig

    ckpt = tmp_path / "prev" / "model.safetensors"
    with pytest.raises(ValueError, match="dagger_round0 .* needs dagger_episodes > 0 and a single bank"):
        StudyConfig(out=str(tmp_path), dagger_round0=str(ckpt))
    with pytest.raises(ValueError, match="a single bank"):
        StudyConfig(out=str(tmp_path), dagger_episodes=2, banks=("dynamem", "slot"), dagger_round0=str(ckpt))
    cfg = StudyConfig(out=str(tmp_path / "s"), tasks=("PickPlace",), dagger_episodes=2, jobs=1,
                      dagger_round0=str(ckpt))
    logs: list[str] = []
    st = Study(cfg, log=logs.append)
    trained: list = []
    st._train_arm = lambda *a: trained.append(a)
    st._parallel = lambda jobs: trained.extend(j[1] for j in jobs)
    st.train()
    assert trained == [] and any("not trained here" in x for x in logs)
    with pytest.raises(FileNotFoundError, match="dagger_round0 .*no such checkpoint"):
        st.dagger()
    ckpt.parent.mkdir(parents=True)
    _model_for(ckpt, "PickPlace", "PutBackBlock")
    assert st.round_policy("dynamem", 1) == ckpt
    assert st.round_policy("dynamem", 2) == st.round_dir("dynamem", 1) / "model.safetensors"
    # several files, routed by prompt as one memvla server routes them: all must be there, and round 1 gets them all
    other = tmp_path / "other.safetensors"
    listed = Study(StudyConfig(out=str(tmp_path / "s2"), tasks=("PickPlace", "PressButtonN"), dagger_episodes=2,
                               jobs=1, dagger_round0=f"{ckpt}, {other}"), log=logs.append)
    with pytest.raises(FileNotFoundError, match="no such checkpoint .*other.safetensors"):
        listed.round_policy("dynamem", 1)
    _model_for(other, "PressButtonN", "BinFill")
    assert listed.round_policy("dynamem", 1) == f"{ckpt},{other}"
    # a task whose prompts no listed file knows is refused before the study collects anything
    uncovered = Study(StudyConfig(out=str(tmp_path / "s3"), tasks=("PickPlace", "ReopenDrawer"), dagger_episodes=2,
                                  jobs=1, dagger_round0=f"{ckpt},{other}"), log=logs.append)
    uncovered.collect = lambda: pytest.fail("collected before checking dagger_round0")
    with pytest.raises(ValueError, match="cannot roll out ReopenDrawer: no listed checkpoint knows .*drawer"):
        uncovered.run()
    # files one server cannot serve together (another state size) are refused by the check, as by the server
    from dynamem.memvla.checkpoint import load_checkpoint, save_checkpoint
    from dynamem.memvla.model import MemVLAConfig, MemVLANet
    from dynamem.server.adapters.memvla import MemVLAPolicy

    pbn = load_checkpoint(other).cfg
    odd = tmp_path / "odd.safetensors"
    save_checkpoint(odd, MemVLANet(MemVLAConfig(**(vars(pbn) | {"state_dim": pbn.state_dim + 1}))))
    mixed = Study(StudyConfig(out=str(tmp_path / "s5"), tasks=("PickPlace", "PressButtonN"), dagger_episodes=2,
                              jobs=1, dagger_round0=f"{ckpt},{odd}"), log=logs.append)
    with pytest.raises(ValueError, match="disagree on state_dim"):
        mixed.check_round0()
    with pytest.raises(ValueError, match="disagree on state_dim"):
        MemVLAPolicy(f"{ckpt},{odd}")
    # once every round-1 rollout is there (a resumed study), the files are no longer needed
    for task in ("PickPlace", "PressButtonN"):
        mixed.dagger_demo("dynamem", task, 1).parent.mkdir(parents=True, exist_ok=True)
        mixed.dagger_demo("dynamem", task, 1).write_bytes(b"")
    odd.unlink()
    assert not mixed.round0_pending() and mixed.round_policy("dynamem", 1) == f"{ckpt},{odd}"
    # one fixed count is enough when only that count's prompt is known; every count needs every prompt
    from dynamem.sim_eval.tasks import get_task_class

    three = _model_for(tmp_path / "bf3.safetensors", only=tuple(get_task_class("BinFill").instructions(n_cubes=3)))
    assert len(load_checkpoint(three).cfg.prompts) < len(get_task_class("BinFill").instructions())
    bf = Study(StudyConfig(out=str(tmp_path / "s4"), tasks=("BinFill",), dagger_episodes=2, jobs=1,
                           dagger_round0=str(three), task_options={"BinFill": {"n_cubes": 3}}), log=logs.append)
    assert bf.check_round0() == [str(three)]
    every = Study(StudyConfig(out=str(tmp_path / "s6"), tasks=("BinFill",), dagger_episodes=2, jobs=1,
                              dagger_round0=str(three)), log=logs.append)
    with pytest.raises(ValueError, match="cannot roll out BinFill"):
        every.check_round0()


def test_share_across_banks_rolls_out_once_and_trains_one_control(tmp_path, monkeypatch):
    """``share_across_banks``: one DAgger rollout (the first bank's policy) that every bank caches with its own
    bank and trains on, every bank's memory arm and a single control arm in one side-by-side batch, and eval
    configs that serve that control once. The commands are recorded, not run."""
    from dynamem.memvla.study import Study, StudyConfig
    from dynamem.sim_eval.eval_cli import eval_config

    from dynamem.cli import build_parser

    ckpt = _model_for(tmp_path / "r0.safetensors", "PickPlace", "PutBackBlock")   # the study reads its prompts
    banks = ("dynamem", "multibank", "slot")
    with pytest.raises(ValueError, match="share_across_banks"):       # without sharing: one bank only
        StudyConfig(out=str(tmp_path), dagger_episodes=2, banks=banks, dagger_round0=str(ckpt))
    cfg = StudyConfig(out=str(tmp_path / "s"), tasks=("PutBackBlock",), banks=banks, dagger_episodes=2,
                      dagger_round0=str(ckpt), share_across_banks=True, jobs=2)
    st = Study(cfg, log=lambda *_: None)
    assert st.arms("dynamem") == ("memory", "control") and st.arms("slot") == ("memory",)
    assert len({st.dagger_demo(b, "PutBackBlock") for b in banks}) == 1
    assert st.dagger_cache("slot", "PutBackBlock") != st.dagger_cache("dynamem", "PutBackBlock")
    rolled, batches, cached = [], [], []

    def parallel(jobs):
        if jobs and jobs[0][1][2] == "dynamem.memvla.dagger":
            for _, argv, _ in jobs:
                rolled.append(argv)
                out = Path(argv[argv.index("-o") + 1])
                out.parent.mkdir(parents=True, exist_ok=True)
                out.touch()
        else:
            batches.append([build_parser().parse_args(argv[3:]) for _, argv, _ in jobs])

    st._parallel = parallel
    st._run = lambda *args: cached.append(args) if args[:2] == ("memory", "cache") else None
    monkeypatch.setattr("dynamem.memvla.relabel.is_relabelled", lambda path: True)
    st.train()
    st.dagger()
    assert len(rolled) == 1 and rolled[0][rolled[0].index("--checkpoint") + 1] == str(ckpt)
    assert sorted(a[a.index("--memory") + 1] for a in cached) == sorted(banks)      # one cache per bank
    assert len(batches) == 1                                                     # every final arm at once
    runs = sorted(ns.out.split("/train/")[1] for ns in batches[0])
    assert runs == ["dynamem/control", "dynamem/memory", "multibank/memory", "slot/memory"]
    order = [ns.out.split("/train/")[1] for ns in batches[0]]     # most slots read first (96, 32, 32, 8)
    assert order == ["multibank/memory", "dynamem/memory", "dynamem/control", "slot/memory"]
    for ns in batches[0]:
        bank = ns.out.split("/train/")[1].split("/")[0]
        assert ns.demos == [str(st.demo("PutBackBlock")), str(st.dagger_demo(bank, "PutBackBlock"))]
        assert ns.cache == [str(st.cache(bank, "PutBackBlock")), str(st.dagger_cache(bank, "PutBackBlock"))]
    first = eval_config(argparse.Namespace(config=st.eval_config("dynamem")))
    other = eval_config(argparse.Namespace(config=st.eval_config("slot")))
    assert first.arms == ("memory", "zeroed", "control=memvla-control")
    assert other.arms == ("memory", "zeroed") and [s.name for s in other.serve] == ["memvla"]
    assert other.serve[0].args["checkpoint"].endswith("train/slot/memory/model.safetensors")
    assert "slot" in other.serve[0].flags


def test_share_across_banks_table_gives_every_bank_the_one_control_row(tmp_path):
    """The study table of a shared study: each bank's memory and zeroed rows from its own eval folder, the
    control row of the first bank's folder in every bank, labelled as borrowed in study.md."""
    from dynamem.memvla.study import StudyConfig, render_study, study_table

    def rec(arm, seed, ok):
        return {"arm": arm, "task": "PutBackBlock", "seed": seed, "success": ok, "csr": 100.0 if ok else 50.0,
                "episode_id": f"{arm}-PutBackBlock-{seed}", "failed": False, "steps": 100, "wall_s": 1.0}

    wins = {"dynamem": {"memory": 3, "zeroed": 1, "control": 0}, "slot": {"memory": 2, "zeroed": 0}}
    for bank, arms in wins.items():
        (tmp_path / "eval" / bank / "results").mkdir(parents=True)
        with open(tmp_path / "eval" / bank / "results" / "shard-0-of-1.jsonl", "w") as f:
            for arm, k in arms.items():
                f.writelines(json.dumps(rec(arm, s, s < k)) + "\n" for s in range(4))
    cfg = StudyConfig(out=str(tmp_path), tasks=("PutBackBlock",), banks=("dynamem", "slot"),
                      share_across_banks=True)
    t = study_table(tmp_path, cfg)
    assert t["control_from"] == "dynamem"
    assert {a: t["banks"]["slot"][a]["PutBackBlock"]["successes"] for a in t["banks"]["slot"]} == \
        {"memory": 2, "zeroed": 0, "control": 0}
    assert t["banks"]["dynamem"]["memory"]["PutBackBlock"]["successes"] == 3
    md = render_study(t)
    assert "| slot | control (dynamem's) |" in md and "| dynamem | control |" in md


def test_continue_from_goes_on_from_a_finished_study_with_one_more_dagger_round(tmp_path, monkeypatch):
    """``continue_from = PREV`` with ``dagger_rounds = 2``: nothing is collected, cached or trained for round 0;
    round 2 rolls out PREV's memory arm on the seeds after PREV's round 1, into this study's folder; the final arms
    train on PREV's demos + PREV's round 1 + round 2, each starting from PREV's arm of the same name. A PREV that
    differs in its data or network, has as many rounds, or lacks its arms is refused, naming what to fix. The
    commands are recorded, not run."""
    from dataclasses import asdict

    from dynamem.memvla.study import Study, StudyConfig

    from dynamem.cli import build_parser

    prev = tmp_path / "prev"
    base = {"tasks": ("PickPlace", "BinFill"), "dagger_episodes": 5, "jobs": 1}
    prev_cfg = StudyConfig(out=str(prev), **base)
    prev.mkdir()
    (prev / "study_config.json").write_text(json.dumps(asdict(prev_cfg)))
    cfg = StudyConfig(out=str(tmp_path / "next"), continue_from=str(prev), dagger_rounds=2, steps=300, **base)

    with pytest.raises(ValueError, match="needs dagger_episodes > 0, and no dagger_round0"):
        StudyConfig(out=str(tmp_path), continue_from=str(prev), dagger_round0="x.safetensors", dagger_episodes=5)
    with pytest.raises(FileNotFoundError, match="no study_config.json"):
        Study(StudyConfig(out=str(tmp_path / "n"), continue_from=str(tmp_path / "nowhere"), **base))
    with pytest.raises(ValueError, match=r"dim = 64 differ from that study's \(128\)"):
        Study(StudyConfig(out=str(tmp_path / "n"), continue_from=str(prev), dagger_rounds=2, dim=64, **base))
    with pytest.raises(ValueError, match="ran 1 DAgger round.*set it above 1"):
        Study(StudyConfig(out=str(tmp_path / "n"), continue_from=str(prev), **base))
    # the saved config is compared, not re-validated: one that today's rules refuse (aux_progress with the belief
    # injection) and that predates a setting (no "mem_pool": today's default) still continues
    old = tmp_path / "old"
    old.mkdir()
    saved = {**asdict(prev_cfg), "inject": "belief", "aux_task": 1.0, "aux_stage": 1.0, "aux_progress": 0.5}
    del saved["mem_pool"]
    with pytest.raises(ValueError, match="aux_progress and aux_past"):
        StudyConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})
    (old / "study_config.json").write_text(json.dumps(saved))
    kw = {**base, "inject": "belief", "aux_task": 1.0, "aux_stage": 1.0, "aux_progress": 0.0}
    assert Study(StudyConfig(out=str(tmp_path / "n"), continue_from=str(old), dagger_rounds=2, **kw)).prev_rounds == 1
    with pytest.raises(ValueError, match=r"mem_pool = 8 differ from that study's \(4\)"):
        Study(StudyConfig(out=str(tmp_path / "n"), continue_from=str(old), dagger_rounds=2, mem_pool=8, **kw))

    logs: list[str] = []
    st = Study(cfg, log=logs.append)
    ran: list = []
    st._run = lambda *args: ran.append(args)
    st.collect(), st.relabel(), st.caches(), st.train()
    assert ran == [] and sum("(continue_from)" in x for x in logs) == 4
    assert st.demo("BinFill") == prev / "demos" / "BinFill.h5"
    assert st.dagger_demo("dynamem", "BinFill", 1) == prev / "dagger" / "dynamem" / "BinFill.h5"
    assert st.dagger_cache("dynamem", "BinFill", 2) == tmp_path / "next" / "cache" / "dynamem" / "dagger2-BinFill.h5"
    with pytest.raises(FileNotFoundError, match="that study's memory arm is not trained"):
        st.dagger()

    for arm in ("memory", "control"):
        (prev / "train" / "dynamem" / arm).mkdir(parents=True)
        (prev / "train" / "dynamem" / arm / "model.safetensors").write_bytes(b"")
    trained: list[list[str]] = []
    rolled: list[list[str]] = []
    st._parallel = _recording_jobs(st, trained, rolled)
    monkeypatch.setattr("dynamem.memvla.relabel.is_relabelled", lambda path: True)
    st.dagger()

    assert [_opt(a, "--seed-start") for a in rolled] == [["2005"], ["2005"]]
    assert {_opt(a, "--checkpoint")[0] for a in rolled} == {str(prev / "train/dynamem/memory/model.safetensors")}
    assert all(_opt(a, "-o")[0].startswith(str(tmp_path / "next" / "dagger" / "dynamem" / "round2")) for a in rolled)
    final = {Path(a.out).name: a for a in (build_parser().parse_args(t) for t in trained)}
    assert sorted(final) == ["control", "memory"]
    for arm, f in final.items():
        assert f.init_from == str(prev / "train" / "dynamem" / arm / "model.safetensors")
        assert f.steps == 300 and len(f.demos) == 2 * 3
        assert sum(str(prev) in d for d in f.demos) == 2 * 2       # the demos and round 1 are the previous study's
