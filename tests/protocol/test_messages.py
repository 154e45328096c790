import numpy as np
import pytest
from dynamem.protocol import (
    PROTOCOL_VERSION,
    ActReply,
    ActRequest,
    ArraySpec,
    BadRequest,
    ErrorReply,
    Meta,
    PolicySpec,
    ResetRequest,
    ServerKeys,
    UnknownEpisode,
    VersionMismatch,
    decode_message,
    packb,
    policy_selector,
)


def test_act_request_round_trip():
    req = ActRequest("ep1", 3, {"observation/state": np.zeros(8, np.float32)}, {"zero_memory": True})
    out = decode_message(packb(req.to_wire()), ActRequest)
    assert out.episode_id == "ep1" and out.step == 3 and out.options == {"zero_memory": True}


def test_version_mismatch_names_both_versions():
    wire = ActRequest("e", 0, {}).to_wire()
    wire["v"] = 99
    with pytest.raises(VersionMismatch) as ei:
        decode_message(packb(wire), ActRequest)
    assert "99" in str(ei.value) and str(PROTOCOL_VERSION) in str(ei.value)


@pytest.mark.parametrize("mutate, match", [
    (lambda w: w.pop("episode_id"), "episode_id"),
    (lambda w: w.update(step="3"), "step"),
    (lambda w: w.update(obs=[1, 2]), "obs"),
    (lambda w: w.update(episode_id=""), "episode_id"),
    (lambda w: w.update(step=True), "step"),
])
def test_act_request_validation(mutate, match):
    wire = ActRequest("e", 0, {}).to_wire()
    mutate(wire)
    with pytest.raises(BadRequest, match=match):
        decode_message(packb(wire), ActRequest)


def test_reset_event_checked():
    wire = ResetRequest("e", "begin").to_wire()
    wire["event"] = "restart"
    with pytest.raises(BadRequest, match="begin"):
        decode_message(packb(wire), ResetRequest)


def test_meta_and_reply_round_trip():
    spec = PolicySpec({"observation/state": ArraySpec((None,), "float32"), "prompt": ArraySpec((), "str", False)},
                      7, 10, 20.0, "tokens", 64)
    meta = Meta("s1", "p", "builtin", spec, {"bank": "append"}, "abc")
    assert decode_message(packb(meta.to_wire()), Meta) == meta
    rep = ActReply("e", 1, np.ones((10, 7), np.float32), {"total_ms": 1.0}, {"slots_used": 2}, 3)
    out = decode_message(packb(rep.to_wire()), ActReply)
    assert out.batch_size == 3 and out.memory == {"slots_used": 2}
    np.testing.assert_array_equal(out.actions, rep.actions)


def test_error_reply_maps_to_exception_class():
    exc = ErrorReply.from_wire({"v": PROTOCOL_VERSION, "code": "unknown_episode", "message": "m"}).to_exception()
    assert isinstance(exc, UnknownEpisode) and exc.code == "unknown_episode"
    assert ErrorReply.from_wire({"code": "weird", "message": "x"}).to_exception().code == "internal"


def test_spec_validation_messages_name_the_key():
    spec = PolicySpec({"observation/state": ArraySpec((8,), "float32")})
    with pytest.raises(BadRequest, match="missing required key"):
        spec.validate({})
    with pytest.raises(BadRequest, match="shape"):
        spec.validate({"observation/state": np.zeros(7, np.float32)})
    with pytest.raises(BadRequest, match="dtype"):
        spec.validate({"observation/state": np.zeros(8, np.float64)})
    with pytest.raises(BadRequest, match="must be an array"):
        spec.validate({"observation/state": [0.0] * 8})


def test_keys():
    k = ServerKeys("ns", "pol", "srv-1")
    assert k.endpoint("act") == "dynamem/ns/pol/srv-1/act" and k.token == "dynamem/ns/pol/srv-1"
    assert ServerKeys.from_token(k.token) == k
    assert policy_selector("ns", "pol") == "dynamem/ns/pol/*"
    with pytest.raises(ValueError):
        ServerKeys("ns", "a/b", "s")
    with pytest.raises(ValueError):
        ServerKeys("ns", "p", "*")


def _step_obs(i):
    return {"observation/image": np.full((8, 8, 3), i, np.uint8), "observation/state": np.full(8, i, np.float32)}


def test_act_request_carries_observed_steps_in_order():
    from dynamem.protocol.policy import ObservedStep

    req = ActRequest("ep", 7, _step_obs(7), {}, [ObservedStep(s, _step_obs(s)) for s in (4, 5, 6)])
    out = decode_message(packb(req.to_wire()), ActRequest)
    assert [o.step for o in out.observed] == [4, 5, 6]
    for o in out.observed:
        np.testing.assert_array_equal(o.obs["observation/image"], _step_obs(o.step)["observation/image"])


def test_act_request_without_observed_is_the_old_wire_form():
    """A request with no observed steps encodes exactly as before the field existed, and an old client's map
    (no 'observed' key) decodes to an empty list."""
    req = ActRequest("ep", 2, {"observation/state": np.zeros(8, np.float32)}, {"zero_memory": True})
    old = {"v": PROTOCOL_VERSION, "episode_id": "ep", "step": 2, "obs": {"observation/state": np.zeros(8, np.float32)},
           "options": {"zero_memory": True}}
    assert packb(req.to_wire()) == packb(old)
    assert decode_message(packb(old), ActRequest).observed == ()


@pytest.mark.parametrize("observed, match", [
    ("steps", "observed"),
    ([[1, 2]], r"observed\[0\]"),
    ([{"step": 3, "obs": {}}], "expected 4"),                     # must end at step - 1 (= 4)
    ([{"step": 3, "obs": {}}, {"step": 3, "obs": {}}], "expected 4"),
    ([{"step": 4}], "obs"),
    ([{"step": "4", "obs": {}}], "step"),
    ([{"step": 4, "obs": [1]}], "obs"),
    ([{"step": 4, "obs": {1: 2}}], "keys must be strings"),
    ([{"step": 5 - 300 + i, "obs": {}} for i in range(300)], "over the limit of 256"),
])
def test_observed_steps_are_validated(observed, match):
    wire = ActRequest("e", 5, {}).to_wire()
    wire["observed"] = observed
    with pytest.raises(BadRequest, match=match):
        decode_message(packb(wire), ActRequest)


def test_act_request_validate_against_the_spec():
    from dynamem.protocol.policy import ObservedStep

    spec = PolicySpec({"observation/state": ArraySpec((8,), "float32"),
                       "observation/image": ArraySpec((None, None, 3), "uint8")}, chunk_len=3)
    ok = ActRequest("e", 2, _step_obs(2), {}, [ObservedStep(0, {"observation/state": np.zeros(8, np.float32)}),
                                               ObservedStep(1, _step_obs(1))])
    ok.validate(spec)                                            # observed steps may hold only some keys
    bad = ActRequest("e", 1, _step_obs(1), {}, [ObservedStep(0, {"observation/state": np.zeros(8, np.float64)})])
    with pytest.raises(BadRequest, match="observed step 0: .*dtype float64"):
        bad.validate(spec)
    many = ActRequest("e", 4, _step_obs(4), {}, [ObservedStep(s, {}) for s in range(4)])
    with pytest.raises(BadRequest, match="at most 3 steps"):
        many.validate(spec)


def test_error_replies_never_echo_a_payload_back():
    """Messages and details quote client input (keys, event names, versions): the reply bounds both."""
    from dynamem.protocol import BadRequest, VersionMismatch
    from dynamem.protocol.messages import MAX_ERROR_MESSAGE, ErrorReply

    long_key = "k" * 50_000
    rep = ErrorReply.from_exception(BadRequest(f"observation key {long_key!r} has dtype float64"))
    assert len(rep.message) == MAX_ERROR_MESSAGE and rep.message.endswith("…")
    assert rep.message.startswith("observation key 'kkk")
    v = VersionMismatch("bad version", details={"got": list(range(10_000)), "expected": 1, "name": "x" * 500,
                                                "ok": True, "none": None})
    d = ErrorReply.from_exception(v).details
    assert d["got"] == "<list>" and d["expected"] == 1 and d["ok"] is True and d["none"] is None
    assert len(d["name"]) == 200 and d["name"].endswith("…")
    short = ErrorReply.from_exception(BadRequest("short", details={"reason": "timeout"}))
    assert short.message == "short" and dict(short.details) == {"reason": "timeout"}
    assert len(ErrorReply.from_exception(BadRequest("y" * 5000)).encode()) < 1200
