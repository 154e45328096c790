"""The sim_eval verbs through the real ``dynamem`` parser: collect, sim show, sim list."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from dynamem.sim_eval._robosuite import _IMPORT_NOISE

from dynamem.cli import build_parser


def test_verbs_are_registered_in_the_main_cli():
    p = build_parser()
    args = p.parse_args(["collect", "PickPlace", "--episodes", "3", "--workers", "2", "-o", "x.h5"])
    assert args.func.__name__ == "cmd_collect" and args.episodes == 3 and args.workers == 2
    args = p.parse_args(["sim", "show", "PutBackBlock", "-o", "out"])
    assert args.func.__name__ == "cmd_show"


def test_collect_unknown_task_says_did_you_mean(tmp_path, capsys):
    from dynamem.sim_eval.cli import main

    rc = main(["collect", "PickPlac", "--episodes", "1", "-o", str(tmp_path / "d.h5"), "--no-progress"])
    assert rc == 2
    assert "Did you mean 'PickPlace'" in capsys.readouterr().err


def test_sim_show_writes_png_and_mp4(tmp_path, capsys):
    import imageio.v2 as imageio
    from dynamem.sim_eval.cli import main

    rc = main(["sim", "show", "PickPlace", "-o", str(tmp_path), "--image-size", "64", "--seed", "2"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["success"] and len(res["stage_steps"]) == 2
    png = imageio.imread(res["png"])
    assert png.ndim == 3 and png.shape[0] > 100 and png.std() > 10
    reader = imageio.get_reader(res["mp4"])
    frames = [f for f in reader]
    reader.close()
    assert len(frames) == res["steps"] and frames[0].shape[1] >= 2 * 64 - 16
    assert np.std(frames[0]) > 5


def test_sim_list_prints_the_tasks_and_no_robosuite_import_warnings():
    """A real ``dynamem sim list`` process: the five tasks on stdout, and none of robosuite's import-time warnings
    (private macro file, robosuite_models, mink IK) on either stream."""
    exe = Path(sys.executable).with_name("dynamem")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "dynamem.cli"]
    proc = subprocess.run([*cmd, "sim", "list"], check=False, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "LP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    names = [line.split()[0] for line in proc.stdout.splitlines() if line.strip()]
    assert names == ["BinFill", "PickPlace", "PressButtonN", "PutBackBlock", "ReopenDrawer"], proc.stdout
    out = proc.stdout + proc.stderr
    assert "robosuite WARNING" not in out, out
    for text in _IMPORT_NOISE:
        assert text not in out, out
