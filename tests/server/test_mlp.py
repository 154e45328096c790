import numpy as np
from dynamem.server.adapters import make_backbone


def test_torch_mlp_batch_equals_single():
    p = make_backbone("mlp", width=64, depth=2, threads=1)
    obs = [{"observation/state": np.full(8, i, np.float32)} for i in range(4)]
    batched = p.act_batch(obs, [None] * 4)
    for o, b in zip(obs, batched):
        np.testing.assert_allclose(p.act(o).actions, b.actions, rtol=1e-5, atol=1e-6)
    assert batched[0].actions.shape == (10, 7) and not np.allclose(batched[0].actions, batched[1].actions)
