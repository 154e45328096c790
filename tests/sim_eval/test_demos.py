"""One demo reader: the replay backbone, the offline memory cache and sim_eval's DemoReader list the same demos
in the same order, on a file that holds an incomplete demo (what a collect killed mid-append leaves) and demo
numbers whose text order differs from their numeric order. No robosuite: the file is written here."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from dynamem.memory.cache import DemoFile, build_cache_file, read_cache, read_episodes
from dynamem.memory.config import EncoderConfig, MemoryConfig
from dynamem.protocol import BadRequest, EpisodeContext
from dynamem.server.adapters.replay import make_replay
from dynamem.sim_eval.demos import DemoReader
from dynamem.sim_eval.replay import _select

T, SIZE = 12, 32
WRITE_ORDER = ("demo_10", "demo_1", "demo_2", "demo_0")  # creation order: neither text nor numeric order
INCOMPLETE = "demo_1"
EXPECTED = ["demo_0", "demo_2", "demo_10"]               # complete demos by number


def _write_demo(data: h5py.Group, name: str, complete: bool = True) -> None:
    n = int(name.split("_")[1])
    rng = np.random.default_rng(n)
    g = data.create_group(name)
    g.create_dataset("obs/observation/image", data=rng.integers(0, 255, (T, SIZE, SIZE, 3), dtype=np.uint8))
    g.create_dataset("obs/observation/state", data=rng.standard_normal((T, 8)).astype(np.float32))
    g.create_dataset("actions", data=np.full((T, 7), n / 100, np.float32))  # the demo's number, readable back
    if not complete:
        return  # an append killed before the rest of the datasets and the 'complete' attribute
    g.create_dataset("states", data=np.zeros((T, 5)))
    g.create_dataset("rewards", data=np.zeros(T, np.float32))
    g.create_dataset("dones", data=np.eye(1, T, T - 1, dtype=np.uint8)[0])
    g.create_dataset("stage_flags", data=np.zeros((T, 1), bool))
    g.create_dataset("stage", data=np.zeros(T, np.int16))
    g.create_dataset("fail", data=np.zeros(T, bool))
    g.attrs.update({"seed": 500 + n, "instruction": "press", "stage_names": json.dumps(["press"]),
                    "stage_steps": np.zeros(0, np.int64), "num_samples": T, "success": True})
    g.attrs["complete"] = True


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("demos") / "mixed.h5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "PressButtonN", "type": 1, "env_kwargs": {}})
        data.attrs["task"] = "PressButtonN"
        for name in WRITE_ORDER:
            _write_demo(data, name, complete=name != INCOMPLETE)
        data.create_dataset("not_a_demo", data=np.zeros(3))  # members of data/ other than groups are skipped
    return path


def _recorded_actions(path: Path, name: str) -> np.ndarray:
    with h5py.File(path, "r") as f:
        return f["data"][name]["actions"][()]


def test_the_rule_itself(demo_file):
    with DemoFile(demo_file) as f:
        assert f.names == EXPECTED and f.skipped == [INCOMPLETE] and f.task == "PressButtonN"
        with pytest.raises(KeyError, match="incomplete"):
            f.name(INCOMPLETE)
        with pytest.raises(IndexError, match="3 complete demo"):
            f.name(3)


def test_replay_backbone_offline_cache_and_demo_reader_agree(demo_file, tmp_path):
    # sim_eval's demo loading (and `dynamem replay --episodes`, which picks positions in its names)
    with DemoReader(demo_file) as r:
        reader = [(d.name, d.actions, d.obs["observation/image"]) for d in r]
        assert [r[i].name for i in range(len(r))] == EXPECTED
        assert _select(r.names, "1,demo_10") == [1, 2]
    # the replay backbone: by position, by name, by recorded seed; it serves the demo's own actions
    pol = make_replay(path=str(demo_file))
    served = []
    for i in range(len(EXPECTED)):
        demo = pol.choose(None, None, {"demo": str(i)})
        assert pol.choose("PressButtonN", 500 + int(demo["name"].split("_")[1]), {})["name"] == demo["name"]
        ctx = EpisodeContext(f"e{i}", options={"demo": str(i)})
        pol.setup_episode(ctx)
        served.append((demo["name"], np.concatenate([pol.act({}, ctx).actions for _ in range(T)])))
    # the offline cache: episode positions, and the cache file built from a subset of them
    cache = [(ep.name, ep.prev_actions, ep.frames) for ep in read_episodes(demo_file)]
    build_cache_file(str(demo_file), str(tmp_path / "c.h5"), MemoryConfig(encoder=EncoderConfig(width=16)),
                     episodes=[1, 2])
    _, built = read_cache(str(tmp_path / "c.h5"))

    assert [n for n, *_ in reader] == [n for n, _ in served] == [n for n, *_ in cache] == EXPECTED
    assert [c.name for c in built] == EXPECTED[1:]
    for (name, actions, frames), (_, acts), (_, prev, cframes) in zip(reader, served, cache):
        np.testing.assert_array_equal(actions, _recorded_actions(demo_file, name))  # the same demo's data
        np.testing.assert_array_equal(acts, actions)
        np.testing.assert_array_equal(prev[1:], actions[:-1])  # no prev_action key: actions shifted by one
        np.testing.assert_array_equal(cframes, frames)


def test_a_collect_part_file_reads_as_one_demo(tmp_path):
    """A part file (``<out>.parts/seed_<s>.h5``) holds its demo as ``data/demo``: every reader sees that one."""
    path = tmp_path / "part.h5"
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps({"env_name": "PressButtonN", "env_kwargs": {}})
        _write_demo(f["data"], "demo_7")
        f.move("data/demo_7", "data/demo")
    with DemoReader(path) as r:
        assert r.names == ["demo"] and r[0].seed == 507
    assert [ep.name for ep in read_episodes(path)] == ["demo"]
    assert make_replay(path=str(path)).choose(None, 507, {})["name"] == "demo"


def test_the_incomplete_demo_is_refused_by_every_path(demo_file):
    with DemoReader(demo_file) as r, pytest.raises(KeyError, match="incomplete"):
        r[INCOMPLETE]
    pol = make_replay(path=str(demo_file))
    with pytest.raises(BadRequest, match="no demo 'demo_1'"):
        pol.choose(None, None, {"demo": INCOMPLETE})
    with pytest.raises(BadRequest, match="seed 501"):
        pol.choose("PressButtonN", 501, {})
    with pytest.raises(IndexError, match="episode 3 not in"):
        next(read_episodes(demo_file, [3]))
