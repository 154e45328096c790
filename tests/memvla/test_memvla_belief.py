"""``--inject belief``: the memory heads' decision (hidden variable, stages done) conditions the whole trunk.

Checked on the network directly and through the real ``dynamem train`` verb on a small recorded dataset:
- an untrained belief path is exactly inert (gate 0: bit for bit the memoryless output), and a row whose bank is
  all masked takes the memoryless branch whatever the gate;
- no action gradient reaches the memory encoder or its heads (only the label losses train them), while the
  gate and the belief embedding do get one;
- teacher forcing: the trunk reads the labels where ``belief_use`` says so and the heads' argmax elsewhere;
- a trained checkpoint's zeroed output equals its memory-free output, and resetting its gate makes it inert;
- PutBackBlock's hidden variant (the label its memory heads learn) is the mat nearest the block at step 0.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors.torch")
pytest.importorskip("h5py")

from mvhelpers import train_cli


def _net(**kw):
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    torch.manual_seed(0)
    return MemVLANet(MemVLAConfig(prompts=("p",), dim=32, max_slots=4, prev_action=False, inject="belief",
                                  task_classes=3, stage_classes=4, **kw))


def _inputs(B=5, S=4):
    g = torch.Generator().manual_seed(1)
    image = torch.randint(0, 256, (B, 16, 16, 3), dtype=torch.uint8, generator=g)
    state, prompt = torch.randn(B, 8, generator=g), torch.zeros(B, dtype=torch.int64)
    lat, mask = torch.randn(B, S, 16, 2, 2, generator=g), torch.ones(B, S, dtype=torch.bool)
    mask[1] = False                                           # one all-masked row
    return image, state, prompt, lat, mask


def test_untrained_belief_path_is_inert_and_masked_rows_skip_it():
    net = _net().eval()
    image, state, prompt, lat, mask = _inputs()
    with torch.no_grad():
        with_mem = net(image, state, prompt, lat, mask)
        without = net(image, state, prompt)
        assert torch.equal(with_mem["actions"], without["actions"])
        assert with_mem["task_logits"].shape == (5, 3) and with_mem["stage_logits"].shape == (5, 4)
        net.gate.fill_(0.7)                                   # an open gate changes the rows with memory only
        opened = net(image, state, prompt, lat, mask)
    assert torch.equal(opened["actions"][1], without["actions"][1])
    assert not torch.equal(opened["actions"][0], without["actions"][0])


def test_no_action_gradient_reaches_the_memory_path_and_teacher_forcing_selects_rows():
    net = _net().train()
    image, state, prompt, lat, mask = _inputs()
    with torch.no_grad():
        net.gate.fill_(0.5)
    labels = torch.zeros(5, 7)
    labels[:, 2] = 1.0
    labels[:, 3 + 1] = 1.0
    use = torch.tensor([True, False, True, False, False])
    out = net(image, state, prompt, lat, mask, belief=labels, belief_use=use)
    out["actions_norm"].abs().mean().backward()
    for name, p in net.named_parameters():
        if name.split(".")[0] in ("mem_enc", "dec_query", "dec_attn", "task_head", "stage_head", "slot_pos",
                                  "time_in", "mem_self", "mem_mlp", "mem_norm1", "mem_norm2", "count_emb"):
            assert p.grad is None or not p.grad.any(), f"action loss reached {name}"
    assert net.gate.grad is not None and net.gate.grad.abs().sum() > 0
    assert net.belief_in.weight.grad is not None and net.belief_in.weight.grad.abs().sum() > 0
    # rows fed the labels act as the labels say; rows not fed them act on the heads' argmax
    with torch.no_grad():
        net.eval()
        b_heads = net.belief(*net.decision(prompt, lat, mask)[:2])
        forced = net(image, state, prompt, lat, mask, belief=labels)["actions"]
        own = net(image, state, prompt, lat, mask)["actions"]
        mixed = net(image, state, prompt, lat, mask, belief=labels, belief_use=use)["actions"]
    for r in range(5):
        assert torch.equal(mixed[r], (forced if use[r] else own)[r])
    assert torch.equal(b_heads.sum(-1), torch.full((5,), 2.0))    # one class of each head


def test_belief_training_checkpoint(dataset, tmp_path):
    from dynamem.memvla.checkpoint import load_checkpoint
    from dynamem.memvla.model import prepare_batch
    from dynamem.memvla.train import load_training_data, sample_obs

    demos, cache, _, _ = dataset
    out = tmp_path / "belief"
    summary = train_cli(demos, cache, out, "--steps", "8", "--inject", "belief", "--aux-task", "1", "--aux-stage",
                        "1", "--batch-size", "4", "--dim", "32", "--warmup", "1", "--lr", "3e-2", "--log-every", "1")
    assert summary["steps"] == 8
    net = load_checkpoint(out / "model.safetensors")
    assert net.cfg.inject == "belief" and net.cfg.task_classes == 2 and net.cfg.stage_classes >= 2
    assert float(net.gate.detach().abs().max()) > 0
    rows = [json.loads(x) for x in (out / "loss.jsonl").read_text().splitlines()]
    assert all(r["task"] is not None and r["stage"] is not None for r in rows)
    data = load_training_data([demos], [cache])
    ep = data.episodes[0]
    steps = (0, 5, 40, len(ep.actions) - 1)

    def act(zeroed, memory=True):
        b = prepare_batch([sample_obs(ep, t, zeroed) for t in steps], net.cfg, use_memory=memory)
        with torch.no_grad():
            return net(b.image, b.state, b.prompt, b.latents, b.mask, b.times, b.scene,
                       prev_action=b.prev_action)["actions"]

    free = act(False, memory=False)
    assert torch.equal(act(True), free)                       # zeroed == the model without its memory path
    assert not torch.equal(act(False), free)                  # the trained gate makes the belief matter
    net.reset_memory_gate()
    assert torch.equal(act(False), free)

    # the heads' scores (scripts/memvla_heads*.py): per task, over the valid rows; an unknown variant is skipped
    from dynamem.memvla.heads import head_scores

    vid = {v: i for i, v in enumerate(net.cfg.task_variants)}
    scores = head_scores(net, data.episodes, vid)
    (task, sc), = scores.items()
    assert sc["episodes"] == len(data.episodes) and sc["unknown_variant"] == 0
    assert all(sc[m] is None or 0.0 <= sc[m] <= 1.0 for m in ("v", "s", "cv", "cs")) and sc["v"] is not None
    flipped = {v: (i + 1) % len(vid) for v, i in vid.items()}          # every label wrong where the head is right
    assert head_scores(net, data.episodes, flipped)[task]["v"] == pytest.approx(1.0 - sc["v"], abs=1e-3)
    assert head_scores(net, data.episodes, {})[task] | {"ep": None} == {
        "v": None, "s": None, "cv": None, "cs": None, "ep": None, "episodes": 2, "unknown_variant": 2}


def test_put_back_block_hidden_variant_is_the_start_mat():
    pytest.importorskip("robosuite")
    from dynamem.sim_eval.tasks import get_task_class

    cls = get_task_class("PutBackBlock")
    mats = np.array([[0.12, y, 0.84] for y in (-0.225, -0.075, 0.075, 0.225)])
    for i in range(4):
        obs = {"privileged/block_pos": mats[i] + [0.008, -0.006, 0.0], "privileged/mat_pos": mats}
        assert cls.hidden_variant(obs) == i
    assert get_task_class("ReopenDrawer").hidden_variant({}) == 0     # its stage names name the drawer


def test_head_scene_and_gate_scale():
    from dynamem.memvla.model import MemVLAConfig

    with pytest.raises(ValueError, match="head_scene"):
        MemVLAConfig(prompts=("p",), inject="belief", task_classes=2, stage_classes=2, head_scene=True)
    net = _net(scene_keys=(("privileged/x", 3),), head_scene=True, gate_scale=10.0).eval()
    image, state, prompt, lat, mask = _inputs()
    scene = torch.randn(5, net.cfg.scene_dim)
    with torch.no_grad():
        free = net(image, state, prompt, scene=scene)["actions"]
        assert torch.equal(net(image, state, prompt, lat, mask, scene=scene)["actions"], free)   # gate 0: inert
        a = net.decision(prompt, lat, mask, scene=scene, state=state)[1]
        b = net.decision(prompt, lat, mask, scene=scene + 1.0, state=state)[1]
    assert not torch.equal(a, b)                              # the heads read the current scene
    with pytest.raises(ValueError, match="scene vector and the state"):
        net.decision(prompt, lat, mask)


def test_heads_read_the_previous_action_where_asked():
    """``head_prev_action``: the memory heads' decision depends on observation/prev_action (the gripper rising from
    a press just made, or coming down to make it), an untrained gate still leaves the actions inert, and a batch
    without the previous action is refused; the option needs the heads' scene input and the prev_action input."""
    from dynamem.memvla.model import MemVLAConfig

    for bad in ({"head_scene": False}, {"prev_action": False}):
        with pytest.raises(ValueError, match="head_prev_action needs head_scene and prev_action"):
            MemVLAConfig(prompts=("p",), inject="belief", task_classes=2, stage_classes=2,
                         scene_keys=(("privileged/x", 3),), **({"head_scene": True, "prev_action": True} | bad),
                         head_prev_action=True)
    net = _net(scene_keys=(("privileged/x", 3),), head_scene=True, gate_scale=10.0).eval()
    assert not net.cfg.head_prev_action
    from dynamem.memvla.model import MemVLANet

    torch.manual_seed(0)
    cfg = MemVLAConfig(**(vars(net.cfg) | {"prev_action": True, "head_prev_action": True}))
    net = MemVLANet(cfg).eval()
    assert MemVLAConfig.from_json(cfg.to_json()) == cfg
    image, state, prompt, lat, mask = _inputs()
    scene = torch.randn(5, cfg.scene_dim)
    prev = torch.randn(5, cfg.action_dim)
    with torch.no_grad():
        free = net(image, state, prompt, scene=scene, prev_action=prev)["actions"]
        assert torch.equal(net(image, state, prompt, lat, mask, scene=scene, prev_action=prev)["actions"], free)
        a = net.decision(prompt, lat, mask, scene=scene, state=state, prev_action=prev)[1]
        b = net.decision(prompt, lat, mask, scene=scene, state=state, prev_action=-prev)[1]
    assert not torch.equal(a, b)
    with pytest.raises(ValueError, match="read observation/prev_action"):
        net.decision(prompt, lat, mask, scene=scene, state=state)
