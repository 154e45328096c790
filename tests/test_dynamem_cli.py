"""The command lines a new user meets: every one that README.md and docker/compose.yml show parses into the
intended typed config; the TOML loader (flags over file over defaults, unknown keys refused with a
did-you-mean); and the cheap ones run for real (`dynamem serve --config configs/server_example.toml`, an eval
without a server)."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from dynamem.client.launch import ServerProcess, free_port
from dynamem.server.cli import ServeConfig, serve_config
from dynamem.server.daemon import BatchingConfig, ServerConfig

from dynamem.cli import build_parser
from dynamem.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[list[str]]:
    """The `dynamem ...` lines of README.md's code blocks (comments dropped, continuations joined); an
    optional ``[--flag value]`` is kept with its brackets removed, ``[runs/y ...]`` (a repeat hint) dropped."""
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.DOTALL)
    lines: list[str] = []
    for block in blocks:
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.split("#", 1)[0].strip()
            if line.startswith("dynamem "):
                lines.append(line)
    out = []
    for line in lines:
        line = re.sub(r"\[[^\]]*\.\.\.\]", "", line)
        line = line.replace("[", "").replace("]", "")
        out.append(shlex.split(line)[1:])
    return out


def _compose_commands() -> dict[str, list[str]]:
    """``{service: command}`` of docker/compose.yml (each command is a JSON-style flow list)."""
    out, service, buf = {}, None, None
    for line in (ROOT / "docker" / "compose.yml").read_text().splitlines():
        m = re.match(r"^  (\w+):\s*$", line)
        if m:
            service = m.group(1)
        elif buf is None and line.strip().startswith("command:"):
            buf = line.split("command:", 1)[1]
        elif buf is not None:
            buf += line
        if buf is not None and buf.count("[") == buf.count("]"):
            out[service] = json.loads(buf)
            buf = None
    return out


def test_readme_and_compose_list_the_commands_we_test():
    verbs = {argv[0] for argv in _readme_commands()}
    assert {"serve", "eval", "replay", "report", "memory", "collect", "sim", "router", "info"} <= verbs
    assert set(_compose_commands()) == {"router", "server", "shard0", "shard1"}


@pytest.mark.parametrize("argv", _readme_commands(), ids=lambda a: " ".join(a)[:60])
def test_every_readme_command_line_parses(argv):
    args = build_parser().parse_args(argv)
    assert callable(args.func)
    if argv[0] == "serve" and "--list" not in argv:
        cfg = serve_config(args)
        assert isinstance(cfg, ServeConfig)
    if argv[0] == "eval":
        from dynamem.sim_eval.eval_cli import build_plan, eval_config

        plan = build_plan(eval_config(args))
        if "--config" in argv:          # the main job's path with the memvla checkpoints
            assert len(plan.tasks) == 5 and plan.seeds == (100, 101, 102)
        else:
            assert plan.tasks == ("PickPlace", "PressButtonN") and plan.seeds == tuple(range(100, 110))


def test_readme_eval_line_is_the_intended_config():
    from dynamem.sim_eval.eval_cli import build_plan, eval_config

    (argv,) = [a for a in _readme_commands() if a[0] == "eval" and "--config" not in a]
    cfg = eval_config(build_parser().parse_args(argv))
    assert cfg.tasks == ("PickPlace", "PressButtonN") and cfg.episodes_per_task == 10
    assert cfg.seeds == "100-109" and cfg.shards == 2 and cfg.output == "runs/x"
    assert cfg.shard == "0/2" and cfg.resume and cfg.arms == ("memory", "zeroed")
    plan = build_plan(cfg)
    assert [(a.name, a.policy, dict(a.options)) for a in plan.arms] == [
        ("memory", "scripted", {}), ("zeroed", "scripted", {"zero_memory": True})]


def test_readme_serve_lines_are_the_intended_configs():
    cmds = {" ".join(a): a for a in _readme_commands() if a[0] == "serve"}
    p = build_parser()
    c = serve_config(p.parse_args(cmds["serve builtin --listen tcp/127.0.0.1:7447"]))
    assert c.backbone == "builtin" and c.listen == ("tcp/127.0.0.1:7447",) and not c.memory.wraps
    c = serve_config(p.parse_args(cmds["serve scripted --memory dynamem --encoder builtin"]))
    assert c.backbone == "scripted" and c.memory.wraps and c.memory.config().bank.name == "dynamem"
    (cfg_line,) = [a for a in cmds.values() if "--config" in a]
    c = serve_config(p.parse_args(cfg_line))
    assert c.backbone == "scripted" and c.memory.memory == "dynamem"


def test_compose_command_lines_are_the_intended_configs():
    from dynamem.sim_eval.eval_cli import eval_config

    cmds = _compose_commands()
    p = build_parser()
    r = p.parse_args(cmds["router"])
    assert r.func.__name__ == "run_router" and r.listen == ["tcp/router:7447"]
    s = serve_config(p.parse_args(cmds["server"]))
    assert s.backbone == "scripted" and s.memory.memory == "dynamem"
    assert s.listen == ("tcp/server:7448",) and s.connect == ("tcp/router:7447",)
    for i in (0, 1):
        e = eval_config(p.parse_args(cmds[f"shard{i}"]))
        assert e.tasks == ("PickPlace", "PressButtonN") and e.shard == f"{i}/2"
        assert e.connect == ("tcp/router:7447",) and e.output == "/runs/compose" and e.episodes_per_task == 4


def test_tasks_take_spaces_commas_and_all():
    from dynamem.sim_eval.eval_cli import eval_config

    p = build_parser()
    base = ["eval", "--policy", "p", "-o", "x"]
    a = eval_config(p.parse_args([*base, "--tasks", "PickPlace", "PressButtonN"]))
    b = eval_config(p.parse_args([*base, "--tasks", "PickPlace,PressButtonN"]))
    c = eval_config(p.parse_args([*base, "--tasks", "PickPlace,", "PressButtonN"]))
    assert a.tasks == b.tasks == c.tasks == ("PickPlace", "PressButtonN")
    task_names = pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra").task_names
    assert eval_config(p.parse_args([*base, "--tasks", "all"])).tasks == tuple(task_names())
    with pytest.raises(ConfigError, match="did you mean 'PressButtonN'"):
        eval_config(p.parse_args([*base, "--tasks", "PressButonN"]))


def test_serve_defaults_come_from_the_daemon():
    c = ServeConfig()
    s, b = ServerConfig(), BatchingConfig()
    assert c.server_config() == ServerConfig(policy_name="builtin", zenoh=c.server_config().zenoh)
    assert (c.namespace, c.ttl_s, c.max_sessions, c.batching) == (s.namespace, s.session_ttl_s, s.max_sessions, b)


def test_serve_flags_override_the_file_and_unknown_keys_are_refused(tmp_path):
    p = build_parser()
    f = tmp_path / "s.toml"
    f.write_text('[server]\nnamespace = "filens"\nttl_s = 9\nlisten = ["tcp/127.0.0.1:1"]\n'
                 '[batching]\nmax_batch = 3\nworkers = 2\n[backbone]\nname = "builtin"\nwidth = 8\n')
    c = serve_config(p.parse_args(["serve", "--config", str(f), "--ttl", "5", "--workers", "7",
                                   "--arg", "width=16"]))
    assert c.namespace == "filens" and c.ttl_s == 5 and c.listen == ("tcp/127.0.0.1:1",)
    assert c.batching == BatchingConfig(max_batch=3, workers=7) and c.backbone_args == {"width": "16"}
    c = serve_config(p.parse_args(["serve", "--config", str(f), "--listen", "tcp/127.0.0.1:2"]))
    assert c.listen == ("tcp/127.0.0.1:2",) and c.backbone_args == {"width": 8}
    for text, msg in (("[server]\nnamspace = 'x'\n", "did you mean 'namespace'"),
                      ("[batching]\nmax_batchs = 3\n", "did you mean 'max_batch'"),
                      ("[sever]\nname = 'x'\n", "did you mean 'server'"),
                      ("[memory]\nwindw = 3\n", "did you mean 'window'"),
                      ("[server]\nlog_format = 'xml'\n", "log_format"),
                      ("[batching]\nmax_batch = 0\n", "max_batch")):
        f.write_text(text)
        with pytest.raises(ConfigError, match=msg):
            serve_config(p.parse_args(["serve", "--config", str(f)]))


def test_a_config_file_lays_itself_over_its_base(tmp_path):
    """``base = "FILE"`` (relative to the file naming it): keys here win, tables merge key by key, arrays are
    replaced whole, bases chain; a cycle, a missing base and a base that is not a path are refused by name."""
    from dynamem.config import load_toml

    (tmp_path / "sub").mkdir()
    (tmp_path / "root.toml").write_text('[server]\nnamespace = "root"\nttl_s = 9\nlisten = ["tcp/127.0.0.1:1", '
                                        '"tcp/127.0.0.1:2"]\n[batching]\nmax_batch = 3\n')
    (tmp_path / "sub" / "mid.toml").write_text('base = "../root.toml"\n[server]\nttl_s = 4\n'
                                               'listen = ["tcp/127.0.0.1:3"]\n')
    (tmp_path / "sub" / "top.toml").write_text('base = "mid.toml"\n[batching]\nworkers = 2\n')
    conf = load_toml(tmp_path / "sub" / "top.toml", ("server", "batching"))
    assert conf == {"server": {"namespace": "root", "ttl_s": 4, "listen": ["tcp/127.0.0.1:3"]},
                    "batching": {"max_batch": 3, "workers": 2}}
    c = serve_config(build_parser().parse_args(["serve", "--config", str(tmp_path / "sub" / "top.toml")]))
    assert c.namespace == "root" and c.ttl_s == 4 and c.batching == BatchingConfig(max_batch=3, workers=2)
    (tmp_path / "root.toml").write_text('base = "sub/top.toml"\n')
    with pytest.raises(ConfigError, match="a cycle"):
        load_toml(tmp_path / "sub" / "top.toml", ("server", "batching"))
    (tmp_path / "root.toml").write_text('base = "gone.toml"\n')
    with pytest.raises(ConfigError, match=r"gone.toml does not exist \(the base of .*mid.toml"):
        load_toml(tmp_path / "sub" / "top.toml", ("server", "batching"))
    (tmp_path / "root.toml").write_text("base = 3\n")
    with pytest.raises(ConfigError, match="base must be the path of a TOML file"):
        load_toml(tmp_path / "sub" / "top.toml", ("server", "batching"))
    (tmp_path / "root.toml").write_text('[sever]\nname = "x"\n')
    with pytest.raises(ConfigError, match="root.toml: unknown table .*did you mean 'server'"):
        load_toml(tmp_path / "sub" / "top.toml", ("server", "batching"))


def test_eval_flags_override_the_file_and_unknown_keys_are_refused(tmp_path):
    from dynamem.sim_eval.eval_cli import build_plan, eval_config

    p = build_parser()
    f = tmp_path / "e.toml"
    f.write_text('[eval]\ntasks = ["PickPlace"]\nseeds = "1-3"\npolicy = "p"\noutput = "o"\nshards = 2\n'
                 'image_size = 96\nresume = true\n[eval.horizons]\nPickPlace = 50\n'
                 '[eval.task_options.PressButtonN]\nn_presses = 2\n'
                 '[[serve]]\nbackbone = "scripted"\nflags = ["--memory", "dynamem"]\n[serve.args]\nk = 1\n')
    c = eval_config(p.parse_args(["eval", "--config", str(f), "--shards", "3", "--tasks", "PickPlace",
                                  "PressButtonN", "--task-option", "PressButtonN.n_presses=1",
                                  "--serve", "ctl=scripted-memoryless", "--serve-flags", "--memory none"]))
    assert c.shards == 3 and c.image_size == 96 and c.resume and c.tasks == ("PickPlace", "PressButtonN")
    assert c.horizons == {"PickPlace": 50} and c.task_options == {"PressButtonN": {"n_presses": 1}}
    assert [(s.backbone, s.policy, dict(s.args), s.flags) for s in c.serve] == [
        ("scripted", "scripted", {"k": "1"}, ("--memory", "dynamem", "--memory", "none")),
        ("scripted-memoryless", "ctl", {}, ("--memory", "none"))]
    assert build_plan(c).rollout.horizon_of("PickPlace") == 50
    for text, msg in (("[eval]\nepisodes_per_tsk = 3\n", "did you mean 'episodes_per_task'"),
                      ("[evl]\n", "did you mean 'eval'"),
                      ("[[serve]]\nbackbone = 'x'\nflag = []\n", "did you mean 'flags'"),
                      ("[eval]\nvideo = 'some'\n", "video must be"),
                      ("[eval]\ntasks = ['PickPlace']\nshard = '0/2'\n[[serve]]\nbackbone = 'x'\n", "--shard")):
        f.write_text(text)
        with pytest.raises(ConfigError, match=msg):
            eval_config(p.parse_args(["eval", "--config", str(f), "--tasks", "PickPlace"]))


@pytest.mark.parametrize("name", ["main.toml", "main_scripted.toml", "eval_example.toml"])
def test_shipped_eval_configs_parse(name):
    from dynamem.sim_eval.eval_cli import build_plan, eval_config

    cfg = eval_config(build_parser().parse_args(["eval", "--config", str(ROOT / "configs" / name)]))
    plan = build_plan(cfg)
    assert len(plan.tasks) == 5 and cfg.image_size == 128
    if name == "main.toml":     # the README's main job: the trained memvla policy in three arms + the oracle
        assert cfg.resume and cfg.report and cfg.shards == 2
        assert [(s.backbone, s.name) for s in cfg.serve] == [("memvla", "memvla"), ("memvla", "memvla-control"),
                                                             ("scripted", None)]
        for s in cfg.serve[:2]:     # the committed checkpoints (a comma-separated list would be routed by prompt)
            for c in s.args["checkpoint"].split(","):
                assert (ROOT / c).is_file(), c
        assert [(a.name, a.policy) for a in plan.arms] == [("memory", "memvla"), ("zeroed", "memvla"),
                                                           ("control", "memvla-control"), ("oracle", "scripted")]
    if name == "main_scripted.toml":
        assert cfg.resume and cfg.report and cfg.shards == 2
        assert [s.backbone for s in cfg.serve] == ["scripted", "scripted-memoryless"]
        assert [(a.name, a.policy) for a in plan.arms] == [("memory", "scripted"), ("zeroed", "scripted"),
                                                           ("control", "scripted-memoryless")]


def test_serve_help_points_at_the_example_config():
    text = subprocess.run([sys.executable, "-m", "dynamem.cli", "serve", "--help"], capture_output=True,
                          text=True, timeout=60, check=False).stdout
    assert "configs/server_example.toml" in text and "server/cli.py" not in text


def test_serve_with_the_example_config_for_real(tmp_path):
    """`dynamem serve --config configs/server_example.toml` (listen/namespace overridden by flags) serves."""
    from serverprocs import make_client

    sp = ServerProcess(None, "--config", str(ROOT / "configs" / "server_example.toml"), name="scripted")
    try:
        sp.start(timeout_s=60)
        c = make_client(sp, timeout_s=20.0)
        try:
            c.connect()
            assert c.meta.policy == "scripted" and "scripted" in c.meta.backbone
            assert c.meta.memory  # the [memory] table put DynaMem in front
        finally:
            c.close()
    finally:
        sp.stop()


def test_eval_without_a_server_says_so_in_one_line(tmp_path):
    port = free_port()  # nobody listens there
    res = subprocess.run([sys.executable, "-m", "dynamem.cli", "eval", "--policy", "scripted", "--tasks",
                          "PickPlace", "PressButtonN", "--seeds", "100", "--shards", "2", "--connect",
                          f"tcp/127.0.0.1:{port}", "--progress", "none", "-o", str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=120, check=False,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert res.returncode != 0
    lines = [x for x in res.stderr.splitlines() if x.startswith("dynamem eval:")]
    assert len(lines) == 1, res.stderr
    assert "dynamem serve scripted" in lines[0] and "--serve scripted" in lines[0]
    assert "Traceback" not in res.stderr and "--resume" not in res.stderr and "exited with" not in res.stderr


def test_replay_with_serve_replay_defaults_the_demo_file(tmp_path):
    """`dynamem replay demos.h5 --policy replay --serve replay`: the embedded replay backbone replays the
    command's own demo file (no `--serve-arg path=...` needed) and gives the recorded actions back exactly."""
    pytest.importorskip("h5py", reason="needs the sim extra")
    import numpy as np
    from dynamem.sim_eval.collect import CollectConfig, DemoFile, ExpertEpisode, write_part_file
    from dynamem.sim_eval.scoring import EpisodeScore

    out, T = tmp_path / "demos.h5", 12
    rng = np.random.default_rng(0)
    ep = ExpertEpisode(seed=0, score=EpisodeScore(2, 2, (5, 10), False), steps=T, instruction="x",
                       stage_names=("a", "b"))
    ep.obs = {"observation/image": list(rng.integers(0, 255, (T, 32, 32, 3), dtype=np.uint8)),
              "observation/state": list(rng.standard_normal((T, 8)).astype(np.float32))}
    ep.actions, ep.states = list(rng.uniform(-1, 1, (T, 7)).astype(np.float32)), list(np.zeros((T, 20)))
    ep.rewards, ep.stage, ep.fail = [0.0] * T, [0] * T, [False] * T
    ep.stage_flags = list(np.zeros((T, 2), bool))
    write_part_file(tmp_path / "seed_0.h5", ep)
    cfg = CollectConfig(task="PickPlace", episodes=1, out=str(out), image_size=32, cameras=("agentview",))
    assert DemoFile(out, cfg).append_part(tmp_path / "seed_0.h5")
    res = subprocess.run([sys.executable, "-m", "dynamem.cli", "replay", str(out), "--policy", "replay", "--serve",
                          "replay", "--namespace", f"rp{os.getpid()}"], capture_output=True, text=True,
                         timeout=120, check=False, env={**os.environ, "MUJOCO_GL": "egl"})
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "demos-replay" / "summary.json").read_text())
    (e,) = summary["episodes"]
    assert e["steps"] == T and e["exact_action_steps"] == T and e["action_max_abs"] == 0.0


@pytest.mark.parametrize("verb,text", [("serve", "[batching]\nmax_wait = 2\n"),
                                       ("eval", "[eval]\ntasks = ['PickPlace']\nepisodes = 3\n")])
def test_a_config_typo_is_one_line_with_a_suggestion(tmp_path, verb, text):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    res = subprocess.run([sys.executable, "-m", "dynamem.cli", verb, "--config", str(f), "-o" if verb == "eval"
                          else "--name", "x"], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode != 0 and "Traceback" not in res.stderr
    (line,) = [x for x in res.stderr.splitlines() if x.startswith(f"dynamem {verb}:")]
    assert "did you mean" in line and str(f) in line


def test_one_shard_without_a_server_says_so_in_one_line(tmp_path):
    """`--shard i/N` (the compose shards) cannot take `--serve`: the line names only `dynamem serve`."""
    port = free_port()
    res = subprocess.run([sys.executable, "-m", "dynamem.cli", "eval", "--policy", "scripted", "--tasks",
                          "PickPlace", "--seeds", "100", "--shard", "0/2", "--connect", f"tcp/127.0.0.1:{port}",
                          "-o", str(tmp_path / "run")], capture_output=True, text=True, timeout=120, check=False,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert res.returncode != 0 and "Traceback" not in res.stderr
    (line,) = [x for x in res.stderr.splitlines() if x.startswith("dynamem eval:")]
    assert f"dynamem serve scripted --listen tcp/127.0.0.1:{port}" in line and "--serve" not in line


def test_the_verbs_that_resume_say_so_on_ctrl_c_and_the_others_do_not(monkeypatch, capsys):
    """Ctrl-C in a verb: exit 130 and one line; the verbs whose work is appended as it finishes (collect, eval,
    study, train mark themselves in their parser) add that the same command resumes; serve and report do not."""
    import argparse

    from dynamem import cli

    def verbs(parser):
        return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices

    marked = {v for v, p in verbs(build_parser()).items() if p.get_default("resumable")}
    assert marked == {"collect", "eval", "study", "train"}

    def interrupted(args):
        raise KeyboardInterrupt

    real = cli.build_parser
    for verb, argv, hint in (("train", ["train", "--demos", "d.h5", "--cache", "c.h5", "--out", "o"], True),
                             ("report", ["report", "runs/x"], False)):
        def build(verb=verb):
            parser = real()
            verbs(parser)[verb].set_defaults(func=interrupted)      # the verb's handler meets Ctrl-C
            return parser

        monkeypatch.setattr(cli, "build_parser", build)
        assert cli.main(argv) == 130
        line = capsys.readouterr().err.strip()
        assert line == f"dynamem {verb}: interrupted" + ("; re-running the same command resumes it" if hint else "")
