"""CV4x8x8 contract of both encoders, the Cosmos TorchScript loading path, and the sliding-window contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dynamem.memory.encoders import BuiltinCausalEncoder, CosmosTokenizerEncoder
from dynamem.memory.window import RollingFrameBuffer, SlidingWindowEncoder, episode_window, window_indices
from memhelpers import random_frames

pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")


def clip(T, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand((1, 3, T, size, size), generator=g) * 2 - 1


@pytest.mark.parametrize("T", [1, 5, 17])
def test_builtin_contract_shapes(T):
    enc = BuiltinCausalEncoder(width=16)
    z = enc.encode(clip(T))
    assert z.shape == (1, 16, 1 + (T - 1) // 4, 4, 4) and z.dtype == torch.float32


def test_builtin_256_gives_16x32x32():
    z = BuiltinCausalEncoder(width=8).encode(clip(1, 256))
    assert z.shape == (1, 16, 1, 32, 32)


@pytest.mark.parametrize("shape,msg", [((1, 3, 4, 32, 32), "1 \\+ 4k"), ((1, 3, 5, 30, 32), "multiple of 8"),
                                       ((2, 3, 5, 32, 32), "batch size 1")])
def test_builtin_refuses_illegal_clips(shape, msg):
    with pytest.raises(ValueError, match=msg):
        BuiltinCausalEncoder(width=8).encode(torch.zeros(shape))


def test_builtin_is_causal_and_pads_with_the_first_frame():
    enc = BuiltinCausalEncoder(width=16)
    x = clip(17)
    z = enc.encode(x)
    y = x.clone()
    y[:, :, 9:] = -y[:, :, 9:]                      # change the future of frame 8
    zy = enc.encode(y)
    assert torch.equal(z[:, :, :3], zy[:, :, :3])   # slices 0..2 cover frames <= 8
    assert not torch.equal(z[:, :, 3:], zy[:, :, 3:])
    # slice 0 sees frame 0 alone (the past is frame 0 repeated)
    assert torch.equal(enc.encode(x[:, :, :1])[:, :, 0], z[:, :, 0])
    # a clip that starts with the first frame repeated gives the same latest slice as the short clip
    rep = torch.cat([x[:, :, :1].expand(-1, -1, 12, -1, -1), x[:, :, :5]], dim=2)
    assert torch.allclose(enc.encode(rep)[:, :, -1], enc.encode(x[:, :, :5])[:, :, -1], atol=1e-6)


def test_builtin_weights_are_deterministic():
    a, b = BuiltinCausalEncoder(width=16, seed=3), BuiltinCausalEncoder(width=16, seed=3)
    assert a.fingerprint == b.fingerprint != BuiltinCausalEncoder(width=16, seed=4).fingerprint
    x = clip(17)
    assert torch.equal(a.encode(x), b.encode(x))


class _TinyCosmos(torch.nn.Module):
    """A stand-in encoder.jit with the CV4x8x8 contract; returns a tuple like the continuous tokenizer and counts
    its calls."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv3d(3, 16, kernel_size=(4, 8, 8), stride=(4, 8, 8))
        self.calls = 0

    def forward(self, x: torch.Tensor):
        self.calls += 1
        x = torch.cat([x[:, :, :1].expand(-1, -1, 3, -1, -1), x], dim=2)
        return (self.conv(x), x.mean())


@pytest.fixture(scope="module")
def cosmos_file(tmp_path_factory):
    torch.manual_seed(0)
    m = torch.jit.script(_TinyCosmos().eval())
    p = tmp_path_factory.mktemp("cosmos") / "encoder.jit"
    m.save(str(p))
    return str(p)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_cosmos_loader_warms_up_each_shape_and_keeps_the_contract(cosmos_file, dtype):
    enc = CosmosTokenizerEncoder(cosmos_file, dtype=dtype)
    z = enc.encode(clip(17))
    assert z.shape == (1, 16, 5, 4, 4) and z.dtype == torch.float32
    assert enc.module.calls == 4                     # 3 warm-ups + the call
    enc.encode(clip(17, seed=1))
    assert enc.module.calls == 5                     # the shape is warm now
    enc.encode(clip(5))
    assert enc.module.calls == 9                     # a new shape warms up again
    if dtype == "float32":                           # the loader returns exactly what the module computes
        assert torch.equal(z, torch.jit.load(cosmos_file)(clip(17))[0])
    assert enc.fingerprint.startswith(f"cosmos-{dtype}-")


def test_cosmos_loader_through_the_sliding_window(cosmos_file):
    sw = SlidingWindowEncoder(CosmosTokenizerEncoder(cosmos_file, dtype="float32"))
    frames = random_frames(17, 32)
    a = sw.latent_at(list(frames))
    b = sw.latent_at(list(frames))
    assert a.shape == (16, 4, 4) and a.tobytes() == b.tobytes()


def test_cosmos_loader_messages(tmp_path):
    with pytest.raises(FileNotFoundError, match="encoder.jit"):
        CosmosTokenizerEncoder(str(tmp_path / "missing.jit"))
    with pytest.raises(ValueError, match="warm-up"):
        CosmosTokenizerEncoder(str(tmp_path / "missing.jit"), warmup=1)


def test_window_indices_repeat_the_first_frame():
    assert window_indices(0) == [0] * 17
    assert window_indices(4) == [0] * 13 + [1, 2, 3, 4]
    assert window_indices(20) == list(range(4, 21))


def test_rolling_buffer_equals_offline_windows_bitwise(small_encoder):
    frames = random_frames(40)
    buf = RollingFrameBuffer()
    for t in range(40):
        buf.push(frames[t])
        online = buf.window_frames()
        offline = episode_window(frames, t)
        assert all(np.array_equal(a, b) for a, b in zip(online, offline))
        if t % 4 == 0:
            assert small_encoder.latent_at(online).tobytes() == small_encoder.latent_at(offline).tobytes()


def test_rolling_buffer_copies_and_refuses_size_changes():
    buf = RollingFrameBuffer()
    f = np.zeros((16, 16, 3), np.uint8)
    buf.push(f)
    f[:] = 255                                       # the caller reuses its array
    assert buf.window_frames()[-1].max() == 0
    with pytest.raises(ValueError, match="frame size changed"):
        buf.push(np.zeros((8, 8, 3), np.uint8))
    assert buf.nbytes() == 16 * 16 * 3


def test_pin_torch_threads_holds_in_a_thread_that_did_not_set_it():
    """torch.set_num_threads in one thread does not bound another thread's kernels (OpenMP's team size is per
    thread), so a model pinned at start-up and called from a server's act thread ran on every core. After
    pin_torch_threads(1) in the calling thread, one thread of the process does the work."""
    import os
    import threading

    import torch
    from dynamem.memory.encoders import pin_torch_threads

    torch.set_num_threads(1)
    x = torch.randn(768, 768)

    def cpu_ms() -> dict[str, float]:
        out = {}
        for t in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{t}/schedstat") as f:
                    out[t] = int(f.read().split()[0]) / 1e6
            except FileNotFoundError:
                continue
        return out

    busy: dict[str, list[str]] = {}

    def work(tag: str, pin: bool) -> None:
        if pin:
            pin_torch_threads(1)
        before = cpu_ms()
        for _ in range(30):
            x @ x
        after = cpu_ms()
        used = {t: after[t] - before.get(t, 0.0) for t in after}
        me = used[str(threading.get_native_id())]
        busy[tag] = [t for t, ms in used.items() if ms > 0.2 * me]

    for tag, pin in (("plain", False), ("pinned", True)):
        t = threading.Thread(target=work, args=(tag, pin))
        t.start()
        t.join()
    assert len(busy["pinned"]) == 1, busy
