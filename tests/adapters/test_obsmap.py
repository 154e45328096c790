"""Observation maps, the two numpy wire codecs, ``dynamem serve --list`` and the start-up checks."""

from __future__ import annotations

import base64
import importlib.util
import json
import subprocess
import sys
from dataclasses import replace

import msgpack
import numpy as np
import pytest
from dynamem.protocol import BadRequest
from dynamem.server.adapters.obsmap import ImageField, ObsMap, StateField, interpolate_chunk, resize_image
from dynamem.server.adapters.upstream import (
    json_numpy_dumps,
    json_numpy_loads,
    msgpack_numpy_packb,
    msgpack_numpy_unpackb,
)
from serverprocs import free_port
from upstream_fakes import start_fake


def test_resize_with_pad_keeps_aspect_and_centres():
    img = np.full((100, 200, 3), 200, np.uint8)
    out = resize_image(img, (224, 224), "pad")
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert (out[:50] == 0).all() and (out[-50:] == 0).all()  # letterbox rows above and below
    assert (out[60:160] == 200).all()
    assert resize_image(img, (100, 200)) is img  # already at size: untouched
    assert resize_image(img, (50, 50), "stretch").shape == (50, 50, 3)
    with pytest.raises(BadRequest):
        resize_image(np.zeros((4, 4), np.uint8), (2, 2))


def test_resize_with_pad_is_openpis():
    image_tools = pytest.importorskip("openpi_client.image_tools", reason="openpi-client is in the dev extra")
    rng = np.random.default_rng(0)
    for shape, size in (((224, 224, 3), (180, 320)), ((256, 200, 3), (224, 224)), ((48, 64, 3), (224, 224))):
        img = rng.integers(0, 255, shape, dtype=np.uint8)
        np.testing.assert_array_equal(resize_image(img, size), image_tools.resize_with_pad(img, *size))


def test_interpolation_to_the_control_rate():
    up = np.stack([np.arange(5, dtype=np.float32), np.array([0, 0, 1, 1, 1], np.float32)], axis=1)
    out = interpolate_chunk(up, upstream_hz=10, control_hz=20, n_out=10, hold_dims=(1,))
    np.testing.assert_allclose(out[:, 0], [0, 0.5, 1, 1.5, 2, 2.5, 3, 3.5, 4, 4])  # last action held
    np.testing.assert_array_equal(out[:, 1], [0, 0, 0, 0, 1, 1, 1, 1, 1, 1])     # gripper never averaged


def test_map_apply_nests_slices_pads_and_stacks_frames():
    m = ObsMap("t", images=(ImageField("observation/image", ("video", "cam"), (8, 8), frames=3, batch_dims=1),),
               state=(StateField(("state", "a"), 0, 3, pad_to=5), StateField(("state", "b"), 6, 8, batch_dims=2)),
               prompt_dst=("language", "task"), prompt_nest=True, constants={("flag",): 1},
               chunk_len=4, action_dim=2)
    hist = m.new_history()
    state = np.arange(8, dtype=np.float32)
    frames = [np.full((8, 8, 3), i, np.uint8) for i in range(4)]
    body = m.apply({"observation/image": frames[0], "observation/state": state, "prompt": "p"}, hist)
    assert body["video"]["cam"].shape == (1, 3, 8, 8, 3)
    assert [int(f[0, 0, 0]) for f in body["video"]["cam"][0]] == [0, 0, 0]  # first frame repeated
    for f in frames[1:]:
        body = m.apply({"observation/image": f, "observation/state": state}, hist)
    assert [int(f[0, 0, 0]) for f in body["video"]["cam"][0]] == [1, 2, 3]  # the latest three, in order
    np.testing.assert_array_equal(body["state"]["a"], [0, 1, 2, 0, 0])
    assert body["state"]["b"].shape == (1, 1, 2)
    assert body["language"]["task"] == [[""]] and body["flag"] == 1
    with pytest.raises(BadRequest, match="observation/image"):
        m.apply({"observation/state": state}, hist)
    with pytest.raises(BadRequest, match="8 entries|has 4 entries"):
        m.apply({"observation/image": frames[0], "observation/state": state[:4]}, hist)


def test_map_actions_cut_and_refused_shapes():
    m = ObsMap("t", chunk_len=3, action_dim=2)
    np.testing.assert_array_equal(m.actions_from(np.ones((1, 5, 2)), "u"), np.ones((3, 2), np.float32))
    for bad in (np.ones((5, 3)), np.ones((2, 2)), np.full((5, 2), np.nan)):
        with pytest.raises(ValueError):
            m.actions_from(bad, "u")


def test_map_checks_itself_and_the_spec():
    m = ObsMap("t", images=(ImageField("observation/image", ("img",)),), state=(StateField(("s",), 0, 8),))
    spec = m.spec()
    m.check(spec)
    with pytest.raises(ValueError, match="mapped twice"):
        replace(m, state=(StateField(("img",), 0, 8),)).check()
    with pytest.raises(ValueError, match="does not fit a state of 8"):
        replace(m, state=(StateField(("s",), 4, 12),)).check()
    with pytest.raises(ValueError, match="chunk"):
        replace(m, chunk_len=3).check(spec)
    other = replace(spec, observation={k: v for k, v in spec.observation.items() if k != "observation/image"})
    with pytest.raises(ValueError, match="does not declare it"):
        m.check(other)
    with pytest.raises(ValueError, match="hold dimension"):
        replace(m, hold_dims=(9,)).check()


def test_msgpack_numpy_matches_openpi_and_refuses_unsafe_arrays():
    from openpi_client import msgpack_numpy as theirs

    obs = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.float64(2.5), "t": "x", "n": [1, 2]}
    back = theirs.unpackb(msgpack_numpy_packb(obs))
    np.testing.assert_array_equal(back["a"], obs["a"])
    assert back["s"] == 2.5 and back["t"] == "x"
    ours = msgpack_numpy_unpackb(theirs.packb(obs), 1 << 20)
    np.testing.assert_array_equal(ours["a"], obs["a"])
    for dtype, data, shape in (("|O", b"\0" * 8, [1]), ("<f4", b"\0" * 7, [2])):
        evil = msgpack.packb({b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape})
        with pytest.raises(ValueError):
            msgpack_numpy_unpackb(evil, 1 << 20)
    with pytest.raises(ValueError, match="limit"):
        msgpack_numpy_unpackb(b"\0" * 100, 10)


def test_json_numpy_matches_the_published_package():
    json_numpy = pytest.importorskip("json_numpy", reason="json-numpy is in the dev extra")
    obj = {"x": np.arange(4, dtype=np.int16).reshape(2, 2), "v": np.float32(0.5)}
    back = json_numpy.loads(json_numpy_dumps(obj))
    np.testing.assert_array_equal(back["x"], obj["x"])
    ours = json_numpy_loads(json_numpy.dumps(obj), 1 << 20)
    np.testing.assert_array_equal(ours["x"], obj["x"])
    assert float(ours["v"]) == 0.5
    evil = json.dumps({"__numpy__": base64.b64encode(b"\0" * 8).decode(), "dtype": "|O", "shape": [1]})
    with pytest.raises(ValueError):
        json_numpy_loads(evil, 1 << 20)


def _serve(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "dynamem.cli", "serve", *args], capture_output=True, text=True,
                          timeout=timeout, check=False)


def test_serve_list_shows_extras_and_maps():
    r = _serve("--list")
    assert r.returncode == 0, r.stderr
    for name, extra in (("openpi-remote", "openpi-remote"), ("cosmos-http", "cosmos"),
                        ("dreamzero-ws", "dreamzero"), ("gr00t-zmq", "gr00t")):
        line = next(ln for ln in r.stdout.splitlines() if ln.startswith(name + " "))
        assert f"dynamem[{extra}]" in line
    assert "observation/image -> primary_image (224x224, pad)" in r.stdout
    assert "chunk: (20, 7) at 20 Hz, interpolated from the upstream's 10 Hz" in r.stdout
    assert "builtin" in r.stdout.splitlines()


def test_startup_refuses_an_unreachable_upstream_in_one_line():
    port = free_port()
    r = _serve("openpi-remote", "--arg", f"url=ws://127.0.0.1:{port}", "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode != 0
    assert "cannot reach the upstream openpi server" in r.stderr and "probe=false" in r.stderr
    assert "Traceback" not in r.stderr
    r = _serve("openpi-remote", "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode != 0 and "url is required" in r.stderr


@pytest.mark.skipif(importlib.util.find_spec("zmq") is None, reason="gr00t-zmq needs pyzmq (dynamem[dev])")
def test_gr00t_map_is_checked_against_the_modality_config():
    from dynamem.server.adapters import make_backbone
    from dynamem.server.adapters.gr00t_zmq import GR00T_MAP, Gr00tZmqPolicy

    fake = start_fake("gr00t", horizon=16)
    try:
        assert make_backbone("gr00t-zmq", url=fake.url).upstream_metadata["video"]["modality_keys"]
        bad = replace(GR00T_MAP, images=(replace(GR00T_MAP.images[0], dst=("video", "side_view")),))
        with pytest.raises(ValueError, match=r"no video modality \['side_view'\]"):
            Gr00tZmqPolicy((fake.url,), bad)
    finally:
        fake.kill()
