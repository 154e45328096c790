"""The sim_eval verbs through the real ``dynamem`` parser: collect, sim show, sim list."""

import json

import numpy as np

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
