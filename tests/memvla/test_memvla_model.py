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


def _fit(memory: bool, steps=60, head="regression"):
    """-> (the integrated chunk's L1 over the last 10 steps, the gate's opening)."""
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    torch.manual_seed(0)
    net = MemVLANet(MemVLAConfig(prompts=("p",), dim=32, max_slots=4, prev_action=False, action_head=head))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(steps):
        image, state, lat, mask, y = _batch(g)
        if not memory:
            lat, mask = torch.zeros_like(lat), torch.zeros_like(mask)
        out = net(image, state, torch.zeros(len(y), dtype=torch.int64), lat, mask)
        l1 = (out["actions_norm"] - y).abs().mean()
        loss = l1 if head == "regression" else net.flow_loss(out["features"], y, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(l1.item())
    return sum(losses[-10:]) / 10, float(torch.tanh(net.gate.detach()).abs().mean())


@pytest.mark.parametrize("head", ["regression", "flow"])
def test_memory_only_target_is_learned_through_the_zero_gate(head):
    """For the flow head the loss is the velocity's and the check is on the integrated chunk."""
    steps = 60 if head == "regression" else 150
    mem, gate = _fit(True, steps, head)
    ctl, ctl_gate = _fit(False, steps, head)
    assert gate > 0.01 and ctl_gate == 0.0             # no valid slot: the gate gets no gradient at all
    assert ctl > 0.8                                    # without memory the sign is a coin flip: L1 ~ 1
    assert mem < 0.5 * ctl


@pytest.mark.parametrize("head", ["regression", "flow"])
def test_rows_do_not_interact(head):
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    torch.manual_seed(1)
    net = MemVLANet(MemVLAConfig(prompts=("p", "q"), dim=32, max_slots=4, prev_action=False,
                                 action_head=head)).eval()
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


def test_the_flow_head_integrates_its_velocity_from_zero_in_flow_steps_euler_steps():
    """The chunk is x_K of x_(k+1) = x_k + v(x_k, k/K) / K from x_0 = 0, computed here by hand from the head; the
    loss is refused on a regression head, and a bad head name or step count on the config."""
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    torch.manual_seed(3)
    net = MemVLANet(MemVLAConfig(prompts=("p",), dim=32, max_slots=4, prev_action=False, action_head="flow",
                                 flow_steps=3)).eval()
    image, state, lat, mask, y = _batch(torch.Generator().manual_seed(4), B=3)
    with torch.inference_mode():
        out = net(image, state, torch.zeros(3, dtype=torch.int64), lat, mask)
        h, x, dt = out["features"], torch.zeros(3, 70), 1.0 / 3
        for k in range(3):
            x = x + dt * net.head(h, x, torch.full((3,), k * dt))
    assert torch.equal(out["actions_norm"], x.view(3, 10, 7))
    assert torch.equal(out["actions"], out["actions_norm"] * net.action_std + net.action_mean)
    loss = net.flow_loss(h, y, torch.Generator().manual_seed(5))
    assert loss.ndim == 0 and float(loss.detach()) > 0
    reg = MemVLANet(MemVLAConfig(prompts=("p",), dim=32, max_slots=4, prev_action=False))
    with pytest.raises(ValueError, match="action_head='flow'"):
        reg.flow_loss(h, y)
    with pytest.raises(ValueError, match="action_head must be one of"):
        MemVLAConfig(prompts=("p",), action_head="diffusion")
    with pytest.raises(ValueError, match="flow_steps must be >= 1"):
        MemVLAConfig(prompts=("p",), action_head="flow", flow_steps=0)
    with pytest.raises(ValueError, match="inject='decision'"):
        MemVLAConfig(prompts=("p",), action_head="flow", inject="decision", task_classes=1, stage_classes=1)
