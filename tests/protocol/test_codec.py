import math

import msgpack
import numpy as np
import pytest
from dynamem.protocol import BadRequest, Limits, TooLarge, packb, unpackb
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

ROUND_TRIP = {
    "nan_inf": np.array([np.nan, np.inf, -np.inf, 0.0, -0.0], np.float32),
    "zero_d": np.array(3.5, np.float64),
    "empty": np.zeros((0, 3), np.uint8),
    "empty_2": np.zeros((4, 0), np.float32),
    "big_endian": np.arange(6, dtype=">i4").reshape(2, 3),
    "big_endian_f": np.linspace(0, 1, 5).astype(">f8"),
    "bool": np.array([True, False]),
    "uint8_img": np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3),
    "float16": np.array([1.5, -2.25], np.float16),
    "int64": np.array([2**62, -(2**62)], np.int64),
    "fortran": np.asfortranarray(np.arange(12, dtype=np.float32).reshape(3, 4)),
    "sliced": np.arange(20, dtype=np.float32)[::3],
}


@pytest.mark.parametrize("name", sorted(ROUND_TRIP))
def test_array_round_trip(name):
    a = ROUND_TRIP[name]
    b = unpackb(packb({"x": a}))["x"]
    assert b.dtype == a.dtype and b.shape == a.shape
    np.testing.assert_array_equal(b, a)
    assert b.tobytes() == np.ascontiguousarray(a).tobytes()


@pytest.mark.parametrize("value", [np.float32(1.25), np.int16(-7), np.uint64(2**63), np.bool_(True), np.float32(np.nan)])
def test_numpy_scalars(value):
    out = unpackb(packb([value]))[0]
    assert isinstance(out, np.generic) and out.dtype == value.dtype
    assert (math.isnan(out) and math.isnan(value)) or out == value


def test_nesting_and_plain_types():
    obj = {"a": [1, 2.5, "s", None, True, b"raw"], "b": {"c": {"d": np.ones(2, np.float32)}}, "t": (1, 2)}
    out = unpackb(packb(obj))
    assert out["a"] == [1, 2.5, "s", None, True, b"raw"]
    assert out["t"] == [1, 2]
    np.testing.assert_array_equal(out["b"]["c"]["d"], np.ones(2, np.float32))


def test_decode_is_a_view_not_a_copy():
    data = packb({"x": np.arange(1000, dtype=np.float32)})
    x = unpackb(data)["x"]
    assert not x.flags.writeable and not x.flags.owndata  # frombuffer view over the received bytes


@pytest.mark.parametrize("bad", [np.array([object()], dtype=object), np.zeros(2, np.complex64),
                                 np.zeros(2, dtype=[("a", "<i4")]), np.zeros(1, "V4")])
def test_refused_dtypes_on_encode(bad):
    with pytest.raises(TypeError):
        packb({"x": bad})


@pytest.mark.parametrize("dtype", ["|O", "<c8", "|V4"])
def test_refused_dtypes_on_decode(dtype):
    raw = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": dtype, b"shape": [1]},
                        use_bin_type=True)
    with pytest.raises(BadRequest, match="refused"):
        unpackb(raw)


def test_openpi_client_compatibility_both_ways():
    from openpi_client import msgpack_numpy as opm

    obs = {"observation/image": np.random.default_rng(0).integers(0, 255, (8, 8, 3), dtype=np.uint8),
           "observation/state": np.arange(8, dtype=np.float32), "prompt": "pick", "s": np.float32(2)}
    ours = unpackb(opm.packb(obs))
    np.testing.assert_array_equal(ours["observation/image"], obs["observation/image"])
    assert ours["prompt"] == "pick" and ours["s"] == np.float32(2)
    theirs = opm.unpackb(packb(obs))
    np.testing.assert_array_equal(theirs["observation/state"], obs["observation/state"])


def test_limits():
    lim = Limits(max_payload_bytes=1000, max_array_elements=10, max_depth=3)
    with pytest.raises(TooLarge):
        unpackb(b"\0" * 1001, lim)
    with pytest.raises(TooLarge, match="elements"):
        unpackb(packb({"x": np.zeros(11, np.uint8)}), lim)
    deep = {"a": {"b": {"c": {"d": {"e": 1}}}}}
    with pytest.raises(TooLarge, match="nesting"):
        unpackb(packb(deep), lim)


def test_depth_limit_boundary_with_lists_and_wide_payloads():
    """The depth walk is skipped when fewer containers than the limit were decoded (no chain can be deeper);
    the limit itself holds either way: lists count as levels, a wide shallow payload passes."""
    lim = Limits(max_depth=3)
    at_limit = {"a": [{"b": [1]}]}  # depth 3: map > list > map > list
    assert unpackb(packb(at_limit), lim) == at_limit
    with pytest.raises(TooLarge, match="nesting"):
        unpackb(packb({"a": [{"b": [[1]]}]}), lim)  # depth 4, only 5 containers
    with pytest.raises(TooLarge, match="nesting"):
        unpackb(packb([[[[[1]]]]]), lim)  # lists alone
    wide = {f"k{i}": {"x": [i]} for i in range(50)}  # 101 containers, depth 2
    assert unpackb(packb(wide), lim) == wide
    arrays = {f"a{i}": np.zeros(2, np.float32) for i in range(10)}  # array maps and their shape lists count
    assert all(np.array_equal(v, arrays[k]) for k, v in unpackb(packb(arrays), lim).items())


@pytest.mark.parametrize("raw", [b"\xc1", b"not msgpack at all \xff\xfe", b"\x92\x01", packb({"a": 1}) + b"\x01"])
def test_garbage_is_bad_request(raw):
    with pytest.raises(BadRequest):
        unpackb(raw)


def test_lying_array_header():
    raw = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]},
                        use_bin_type=True)
    with pytest.raises(BadRequest, match="data bytes|bytes but shape"):
        unpackb(raw)


dtypes = st.sampled_from(["<f4", ">f4", "<f8", "<i2", ">i8", "|u1", "|b1", "<u4", "<f2"])


@settings(max_examples=150, deadline=None)
@given(hnp.arrays(dtypes, hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5)))
def test_hypothesis_round_trip(a):
    b = unpackb(packb({"k": [a]}))["k"][0]
    assert b.dtype == a.dtype and b.shape == a.shape
    assert b.tobytes() == a.tobytes()


def test_float64_scalars_travel_as_python_floats():
    # np.float64 subclasses float, so msgpack sends it natively (as openpi-client does); the value survives.
    out = unpackb(packb([np.float64(np.nan), np.float64(2.5)]))
    assert math.isnan(out[0]) and out[1] == 2.5
