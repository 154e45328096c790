import numpy as np

from dynamem.protocol.bank_state import diff_bank_states


def test_equal_states_and_each_kind_of_difference():
    s = {"latents": np.zeros((2, 3), np.float32), "mask": np.array([True, False]), "step": 4}
    assert diff_bank_states(s, {**s, "step": 9}) == []
    t = {**s, "latents": s["latents"].copy()}
    t["latents"][1, 2] = np.float32(-0.0)  # equal as a float, different as bytes
    assert diff_bank_states(t, s) == ["latents: 1 element(s) differ"]
    assert diff_bank_states({**s, "mask": np.array([True, True])}, s) == ["mask: 1 element(s) differ"]
    assert "float64" in diff_bank_states({**s, "latents": np.zeros((2, 3))}, s)[0]
    assert diff_bank_states({"mask": s["mask"]}, s, ("server", "cache"))[0].startswith("keys differ: server")
