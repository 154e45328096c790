"""``--inject decision``: memory feeds only a label-supervised decision vector and a gated action residual.

Checked through the real ``dynamem train`` verb on a small recorded dataset: an untrained decision path is exactly
inert (bit for bit the memoryless output), ``--init-from`` + ``--freeze-trunk`` keeps the motor path at the
source checkpoint's values (so the zeroed arm equals the source bit for bit), and the hidden-variable and stage
losses are trained from memory while the residual gate moves off zero."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")
st = pytest.importorskip("safetensors.torch")
pytest.importorskip("h5py")

from mvhelpers import train_cli


def _outputs(net, data, zeroed):
    from dynamem.memvla.model import prepare_batch
    from dynamem.memvla.train import sample_obs

    ep = data.episodes[0]
    obs = [sample_obs(ep, t, zeroed) for t in (0, 5, 40, len(ep.actions) - 1)]
    b = prepare_batch(obs, net.cfg)
    with torch.no_grad():
        return net(b.image, b.state, b.prompt, b.latents, b.mask, b.times, b.scene,
                   prev_action=b.prev_action)["actions"]


def test_untrained_decision_path_is_inert():
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    torch.manual_seed(0)
    net = MemVLANet(MemVLAConfig(prompts=("p",), dim=32, max_slots=4, prev_action=False, inject="decision",
                                 task_classes=3, stage_classes=4)).eval()
    B, S = 5, 4
    image = torch.randint(0, 256, (B, 16, 16, 3), dtype=torch.uint8)
    state, prompt = torch.randn(B, 8), torch.zeros(B, dtype=torch.int64)
    lat, mask = torch.randn(B, S, 16, 2, 2), torch.ones(B, S, dtype=torch.bool)
    mask[1] = False                                           # one all-masked row
    with torch.no_grad():
        with_mem = net(image, state, prompt, lat, mask)
        without = net(image, state, prompt)
    assert torch.equal(with_mem["actions"], without["actions"])
    assert with_mem["task_logits"].shape == (B, 3) and with_mem["stage_logits"].shape == (B, 4)
    assert torch.isfinite(with_mem["task_logits"]).all()
    with pytest.raises(ValueError, match="task_classes"):
        MemVLAConfig(prompts=("p",), inject="decision")


def test_init_from_frozen_trunk_trains_only_the_memory_path(dataset, tmp_path):
    from dynamem.memvla.checkpoint import load_checkpoint

    demos, cache, _, _ = dataset
    base = tmp_path / "control"
    common = ("--batch-size", "4", "--dim", "32", "--warmup", "1", "--lr", "3e-2", "--log-every", "1")
    train_cli(demos, cache, base, "--arm", "control", "--steps", "2", *common)
    out = tmp_path / "dec"
    train_cli(demos, cache, out, "--steps", "6", "--inject", "decision", "--aux-task", "1", "--aux-stage", "1",
              "--init-from", str(base / "model.safetensors"), "--freeze-trunk", *common)
    src, net = load_checkpoint(base / "model.safetensors"), load_checkpoint(out / "model.safetensors")
    assert net.cfg.inject == "decision" and net.cfg.task_classes == 2
    a, b = src.state_dict(), net.state_dict()
    for k, v in a.items():                                    # the motor path is the source's, bit for bit
        if k.split(".")[0] in ("img", "trunk", "head", "prompt_emb") or k.endswith(("_mean", "_std")):
            assert torch.equal(v, b[k]), k
    assert not torch.equal(a["mem_enc.0.weight"], b["mem_enc.0.weight"])   # the memory encoder trained
    assert float(net.res_gate.detach().abs().max()) > 0
    rows = [json.loads(x) for x in (out / "loss.jsonl").read_text().splitlines()]
    assert all(r["task"] is not None and r["stage"] is not None for r in rows)
    # zeroed memory: the decision model acts exactly as its source checkpoint; with memory it does not
    from dynamem.memvla.train import load_training_data

    data = load_training_data([demos], [cache])
    assert torch.equal(_outputs(net, data, zeroed=True), _outputs(src, data, zeroed=True))
    assert not torch.equal(_outputs(net, data, zeroed=False), _outputs(src, data, zeroed=True))


def test_decision_options_are_refused_where_they_do_not_apply(dataset, tmp_path):
    from dynamem.memvla.train import TrainConfig

    demos, cache, _, _ = dataset
    with pytest.raises(ValueError, match="init-from"):
        TrainConfig(demos=(demos,), caches=(cache,), out=str(tmp_path), freeze_trunk=True)
    with pytest.raises(ValueError, match="control arm"):
        TrainConfig(demos=(demos,), caches=(cache,), out=str(tmp_path), arm="control", inject="decision",
                    aux_task=1, aux_stage=1)
    base = {"demos": (demos,), "caches": (cache,), "out": str(tmp_path)}
    with pytest.raises(ValueError, match="aux_progress and aux_past"):     # no trunk readout to train them on
        TrainConfig(**base, inject="belief", aux_task=1, aux_stage=1, aux_progress=0.5)
    with pytest.raises(ValueError, match="aux_task > 0"):                 # the heads would learn nothing
        TrainConfig(**base, inject="belief")
    with pytest.raises(ValueError, match="belief' only"):
        TrainConfig(**base, head_scene=True)
