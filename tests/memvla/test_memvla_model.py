"""The network on its own: the zero-initialised gate does not starve the memory path (a target that only the
memory carries is learned, and the same training without memory cannot learn it), and batch rows are independent."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)


def _batch(g, B=16, S=4):
    label = torch.randint(0, 2, (B,), generator=g).float() * 2 - 1
    image = torch.randint(0, 256, (B, 16, 16, 3), generator=g, dtype=torch.uint8)
    state = torch.randn(B, 8, generator=g)
    lat = torch.zeros(B, S, 16, 2, 2)
    lat[:, 1] = label[:, None, None, None]              # only slot 1, only the memory, carries the label
    mask = torch.zeros(B, S, dtype=torch.bool)
    mask[:, :2] = True
    return image, state, lat, mask, label[:, None, None].expand(B, 10, 7)


def _fit(memory: bool, steps=60):
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    torch.manual_seed(0)
    net = MemVLANet(MemVLAConfig(prompts=("p",), dim=32, max_slots=4, prev_action=False))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(steps):
        image, state, lat, mask, y = _batch(g)
        if not memory:
            lat, mask = torch.zeros_like(lat), torch.zeros_like(mask)
        out = net(image, state, torch.zeros(len(y), dtype=torch.int64), lat, mask)
        loss = (out["actions_norm"] - y).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return sum(losses[-10:]) / 10, float(torch.tanh(net.gate.detach()).abs().mean())


def test_memory_only_target_is_learned_through_the_zero_gate():
    mem, gate = _fit(True)
    ctl, ctl_gate = _fit(False)
    assert gate > 0.01 and ctl_gate == 0.0             # no valid slot: the gate gets no gradient at all
    assert ctl > 0.8                                    # without memory the sign is a coin flip: L1 ~ 1
    assert mem < 0.5 * ctl


def test_rows_do_not_interact():
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    torch.manual_seed(1)
    net = MemVLANet(MemVLAConfig(prompts=("p", "q"), dim=32, max_slots=4, prev_action=False)).eval()
    with torch.no_grad():
        net.gate.fill_(0.7)
    image, state, lat, mask, _ = _batch(torch.Generator().manual_seed(2), B=4)
    mask[2] = False                                      # one row with an all-masked bank
    prompt = torch.tensor([0, 1, 0, 1])
    with torch.inference_mode():
        full = net(image, state, prompt, lat, mask)["actions"]
        for i in range(4):
            one = net(image[i:i + 1], state[i:i + 1], prompt[i:i + 1], lat[i:i + 1], mask[i:i + 1])["actions"]
            assert torch.allclose(one[0], full[i], atol=1e-5), i
        bare = net(image[2:3], state[2:3], prompt[2:3])["actions"]
    assert torch.allclose(bare[0], full[2], atol=1e-5)
    assert torch.isfinite(full).all()
