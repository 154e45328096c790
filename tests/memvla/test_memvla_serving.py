"""The memvla backbone through a real `dynamem serve memvla ... --memory dynamem` process: served actions equal
bit for bit the in-process model (behind the same DynaMem) and the training path (cached reads) on the same
observations; per-request zeroing equals the model with an all-masked bank and with memory removed; a reset
gate makes the memory path exactly inert."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
pytest.importorskip("h5py")
torch.set_num_threads(1)

from mvhelpers import episode_obs, make_dataset, train_cli
from serverprocs import make_client, start_server

STEPS = 80          # past the episode's first anchors: the bank holds several entries by then


def _trained(tmp_path_factory, *flags):
    """A checkpoint from a short real training run, its memory gate opened (tanh(gate) ~ 0.46) so that the memory
    path visibly changes the actions, as it does in a trained model."""
    from dynamem.memvla.checkpoint import load_checkpoint, save_checkpoint

    tmp = tmp_path_factory.mktemp("mvserve")
    demos, cache, cfg_path, cfg = make_dataset(tmp, "dynamem")
    train_cli(demos, cache, tmp / "run", "--steps", "3", "--batch-size", "4", "--dim", "32", "--warmup", "1",
              *flags)
    net = load_checkpoint(tmp / "run" / "model.safetensors")
    with torch.no_grad():
        net.gate.fill_(0.5)
    path = tmp / "open.safetensors"
    save_checkpoint(path, net)
    return {"demos": demos, "cache": cache, "cfg_path": cfg_path, "cfg": cfg, "ckpt": str(path)}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    return _trained(tmp_path_factory)


@pytest.fixture(scope="module")
def trained_flow(tmp_path_factory):
    """The same with the flow-matching action head (``--action-head flow``): its chunk is an Euler integration."""
    return _trained(tmp_path_factory, "--action-head", "flow", "--flow-steps", "4")


def _policy(ckpt, **kw):
    from dynamem.server.adapters.memvla import MemVLAPolicy

    return MemVLAPolicy(ckpt, threads=1, **kw)


def _in_process(trained, zero_at=()):
    from dynamem.memory.middleware import DynaMem
    from dynamem.protocol import EpisodeContext

    mem = DynaMem(_policy(trained["ckpt"]), trained["cfg"])
    ctx = EpisodeContext("local")
    mem.setup_episode(ctx)
    out = []
    for t, o in enumerate(episode_obs(trained["demos"], 0)[:STEPS]):
        ctx.step, ctx.request_options = t, ({"zero_memory": True} if t in zero_at else {})
        out.append(mem.act(o, ctx).actions)
    return np.stack(out)


def test_served_equals_in_process_and_training_path(trained):
    _served_equals_in_process_and_training_path(trained)


def test_the_flow_head_served_equals_in_process_and_training_path(trained_flow):
    """Flow matching keeps the bit-for-bit property: every chunk integrates from the same start (zero), so the
    served chunk is a function of the observation and the bank alone."""
    from dynamem.memvla.checkpoint import load_checkpoint

    net = load_checkpoint(trained_flow["ckpt"])
    assert (net.cfg.action_head, net.cfg.flow_steps) == ("flow", 4)
    _served_equals_in_process_and_training_path(trained_flow)


def _served_equals_in_process_and_training_path(trained):
    from dynamem.memory.cache import config_from_cache, read_cache
    from dynamem.memory.reads import episode_reads
    from dynamem.memvla.model import prepare_batch
    from dynamem.memvla.train import Episode, sample_obs

    zero_at = set(range(60, 70))
    obs = episode_obs(trained["demos"], 0)[:STEPS]
    sp = start_server("memvla", "--arg", f"checkpoint={trained['ckpt']}", "--arg", "threads=1",
                      "--memory", "dynamem", "--memory-config", trained["cfg_path"], "--max-batch", "1",
                      env={"OMP_NUM_THREADS": "1"})
    try:
        c = make_client(sp, timeout_s=30.0)
        assert c.meta.spec.memory == "latents"
        c.begin("mv-0")
        served, infos = [], []
        for t, o in enumerate(obs):
            ch = c.act(o, options={"zero_memory": True} if t in zero_at else None)
            served.append(ch.actions)
            infos.append(ch.info["memory"])
        c.end()
        c.close()
    finally:
        sp.stop()
    served = np.stack(served)
    local = _in_process(trained, zero_at)
    assert served.dtype == np.float32 and served.shape == (STEPS, 10, 7)
    assert served.tobytes() == local.tobytes()

    # the training path: the same network on the reads replayed from the offline cache
    attrs, caches = read_cache(trained["cache"])
    reads = episode_reads(caches[0], config_from_cache(attrs))
    net = _policy(trained["ckpt"]).net
    ep = Episode("e", obs[0]["prompt"], np.stack([o["observation/image"] for o in obs]),
                 np.stack([o["observation/state"] for o in obs]), np.zeros((STEPS, 7), np.float32),
                 np.zeros(STEPS, np.int64), 1, np.ones(STEPS, np.float32), reads,
                 prev_actions=np.stack([o["observation/prev_action"] for o in obs]))
    with torch.inference_mode():
        for t in range(STEPS):
            b = prepare_batch([sample_obs(ep, t, zeroed=t in zero_at)], net.cfg)
            a = net(b.image, b.state, b.prompt, b.latents, b.mask, b.times,
                    prev_action=b.prev_action)["actions"][0].numpy()
            assert a.tobytes() == served[t].tobytes(), t
    # memory mattered: with entries in the bank, memory and zeroed actions differ
    used = [t for t in range(STEPS) if infos[t]["slots_used"] >= 2 and t not in zero_at]
    assert used and all(infos[t]["zeroed"] == (t in zero_at) for t in range(STEPS))
    plain = _in_process(trained, zero_at=set(range(STEPS)))
    assert not np.array_equal(plain[used], served[used])
    # zeroed steps equal the model with memory removed
    bare = _policy(trained["ckpt"], memory=False)
    for t in sorted(zero_at):
        assert bare.act(obs[t]).actions.tobytes() == served[t].tobytes()


def test_zeroed_equals_all_masked_and_reset_gate_is_inert(trained):
    from dynamem.memory.cache import config_from_cache, read_cache
    from dynamem.memory.reads import episode_reads
    from dynamem.memvla.checkpoint import save_checkpoint

    attrs, caches = read_cache(trained["cache"])
    reads = episode_reads(caches[0], config_from_cache(attrs))
    obs = episode_obs(trained["demos"], 0)
    ts = [t for t in range(len(obs)) if int(reads.read_at(t).mask.sum()) >= 2][:: 10]
    assert len(ts) >= 5
    pol = _policy(trained["ckpt"])
    bare = _policy(trained["ckpt"], memory=False)

    def with_mem(p, t, **kw):
        return p.act({**obs[t], **reads.obs_at(t, **kw)}).actions

    masked_only = {**reads.obs_at(ts[0])}
    masked_only["memory/mask"] = np.zeros_like(masked_only["memory/mask"])   # real latents, every slot masked
    assert pol.act({**obs[ts[0]], **masked_only}).actions.tobytes() == bare.act(obs[ts[0]]).actions.tobytes()
    for t in ts:
        zeroed = with_mem(pol, t, zeroed=True)
        assert zeroed.tobytes() == bare.act(obs[t]).actions.tobytes()
        assert not np.array_equal(with_mem(pol, t), zeroed)

    pol.net.reset_memory_gate()
    path = trained["ckpt"].replace(".safetensors", "_reset.safetensors")
    save_checkpoint(path, pol.net)
    reset = _policy(path)
    for t in ts:
        assert with_mem(reset, t).tobytes() == bare.act(obs[t]).actions.tobytes()


def test_server_refuses_bad_requests_with_typed_errors(trained):
    from dynamem.protocol import BadRequest

    obs = episode_obs(trained["demos"], 0)[0]
    pol = _policy(trained["ckpt"])
    with pytest.raises(BadRequest, match="serve it with --memory"):
        pol.act(obs)
    with pytest.raises(BadRequest, match="trained on prompts"):
        _policy(trained["ckpt"], memory=False).act({**obs, "prompt": "dance"})
    from dynamem.server.adapters import make_backbone

    with pytest.raises(ValueError, match="needs --arg checkpoint=PATH"):
        make_backbone("memvla")
    with pytest.raises(ValueError, match="does not exist"):
        make_backbone("memvla", checkpoint=trained["ckpt"] + ".absent")
