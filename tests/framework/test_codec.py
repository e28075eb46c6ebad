"""The codec: round trips, wire details, and decoding garbage raises DecodeError only."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from irmap.framework import codec
from irmap.framework.errors import DecodeError
from irmap.framework.messages import (MESSAGES, IsmPatch, MapSnapshot, NodeStatus, Progress, RunState, Scan, SwapCommit,
                                SwapPrepared, SwapReply, SwapRequest)


def scan(seq=3):
    return Scan(robot="k3", seq=seq, t=0.048, ir=np.arange(9, dtype=np.float32) * 100,
                pose_true=np.array([0.2, 0.3, 1.0]), pose_odom=np.array([0.21, 0.29, 1.01]))


def samples():
    return [
        scan(),
        IsmPatch(robot="k3", seq=7, learner="classic", model_hash="abc", resolution=0.025,
                 cells=np.array([[1, 2], [-3, 4]], np.int32), logodds=np.array([0.85, -0.4], np.float32)),
        MapSnapshot(robot="k3", learner="nn", seq=10, resolution=0.025, origin=np.array([-0.05, -0.05]),
                    logodds=np.ones((3, 4), np.float32), observed=np.eye(3, 4, dtype=np.uint8)),
        Progress(robot="k3", node="grid", seq=-1),
        RunState(robot="k3", state="done", last_seq=99, t=1.6, world="deploy/worlds/demo.yaml"),
        NodeStatus(node="grid", kind="grid", pid=12, uptime_s=1.5, received=3, rejected=1, published=2,
                   extra={"classic.integrated": 3.0}),
        SwapPrepared(robot="k3", learner="nn", token="3f9c0a5e7d21b864", ttl_s=60.0, serving_hash="1a4f5e7730d63aa2",
                     new_hash="9602a45d152e01b7", model_learner="nn_plus", feature_set="beams", feature_version=1,
                     step_ms=0.42, max_step_ms=10.0, path="out/demo/models/nn/9602a45d152e01b7.onnx"),
        SwapCommit(robot="k3", learner="nn", token="3f9c0a5e7d21b864"),
        SwapRequest(robot="k3", learner="nn", name="nn_plus.onnx", model=b"\x08\x07\x00onnx bytes\xff"),
        SwapReply(robot="k3", learner="nn", token="3f9c0a5e7d21b864", takeover_seq=412, old_hash="1a4f5e7730d63aa2",
                  new_hash="9602a45d152e01b7", model_learner="nn_plus", feature_set="beams", feature_version=1,
                  path="out/demo/models/nn/9602a45d152e01b7.onnx"),
    ]


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    payload, encoding = codec.encode(msg)
    assert encoding == f"application/msgpack;{msg.schema_name}/{msg.version}"
    back = codec.decode(payload, encoding)
    assert type(back) is type(msg)
    for name in type(msg).model_fields:
        a, b = getattr(msg, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
        else:
            assert a == b


def test_arrays_are_raw_little_endian_bytes():
    payload, _ = codec.encode(scan())
    body = msgpack.unpackb(payload)
    assert body["ir"]["dtype"] == "<f4" and body["ir"]["shape"] == [9]
    assert body["ir"]["data"] == (np.arange(9, dtype="<f4") * 100).tobytes()
    assert body["pose_true"]["dtype"] == "<f8"


def test_every_message_has_a_distinct_schema_and_key():
    assert len({m.schema_name for m in MESSAGES.values()}) == len(MESSAGES)
    # a query's reply must be on a key the query matches: a request and its reply share one (never published)
    replies = {SwapPrepared: SwapRequest, SwapReply: SwapCommit}
    assert all(r.key_template == q.key_template for r, q in replies.items())
    published = [m for m in MESSAGES.values() if m not in replies]
    assert len({m.key_template for m in published}) == len(published)
    assert scan().key("demo") == "irmap/demo/k3/scan"
    assert IsmPatch.key_pattern("demo", robot="k3") == "irmap/demo/k3/ism/*"


@pytest.mark.parametrize(
    "mutate, fragment",
    [
        (lambda b: b.update(ir={**b["ir"], "shape": [8]}), "bytes for shape"),
        (lambda b: b.update(ir={"dtype": "<f4", "shape": [2, 4], "data": b"\0" * 32}), "shape"),
        (lambda b: b.update(ir={"dtype": "<f4", "shape": [0], "data": b""}), "a scan holds 1 to 64"),
        (lambda b: b.update(ir={"dtype": "<f4", "shape": [65], "data": b"\0" * 260}), "a scan holds 1 to 64"),
        (lambda b: b.update(ir={**b["ir"], "dtype": "O"}), "not allowed"),
        (lambda b: b.update(ir={"dtype": "<f4", "shape": [9], "data": np.full(9, np.nan, "<f4").tobytes()}), "non-finite"),
        (lambda b: b.update(seq=-1), "seq"),
        (lambda b: b.pop("robot"), "robot"),
        (lambda b: b.update(extra_field=1), "extra_field"),
        (lambda b: b.update(pose_true=[0, 0, 0]), "array must be a map"),
    ],
)
def test_invalid_fields_are_refused(mutate, fragment):
    payload, encoding = codec.encode(scan())
    body = msgpack.unpackb(payload)
    mutate(body)
    with pytest.raises(DecodeError) as err:
        codec.decode(msgpack.packb(body, use_bin_type=True), encoding)
    assert fragment in str(err.value)


@pytest.mark.parametrize("encoding", ["application/json", "application/msgpack;irmap.Scan/1",
                                      "application/msgpack;irmap.Nope/1", "application/msgpack", ""])
def test_bad_encodings_are_refused(encoding):
    payload, _ = codec.encode(scan())
    with pytest.raises(DecodeError):
        codec.decode(payload, encoding)


ENCODINGS = st.sampled_from([codec.encoding_of(m) for m in MESSAGES.values()] + ["x", "application/msgpack;"])
MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=8) | st.binary(max_size=64),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=6),
    max_leaves=20,
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(payload=st.binary(max_size=300), encoding=ENCODINGS)
def test_fuzz_random_bytes_raise_decode_error_only(payload, encoding):
    try:
        codec.decode(payload, encoding)
    except DecodeError:
        pass


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(body=st.dictionaries(st.sampled_from(["robot", "seq", "t", "ir", "pose_true", "pose_odom", "cells",
                                             "logodds", "learner", "node", "state", "name", "model", "x"]), MSGPACK_VALUES, max_size=8),
       encoding=ENCODINGS)
def test_fuzz_structured_garbage_raises_decode_error_only(body, encoding):
    try:
        codec.decode(msgpack.packb(body, use_bin_type=True), encoding)
    except DecodeError:
        pass


@settings(max_examples=200, deadline=None)
@given(seq=st.integers(0, 2**40), flip=st.integers(0, 10_000), byte=st.integers(0, 255))
def test_fuzz_corrupted_valid_payloads(seq, flip, byte):
    payload, encoding = codec.encode(scan(seq))
    data = bytearray(payload)
    data[flip % len(data)] = byte
    try:
        codec.decode(bytes(data), encoding)
    except DecodeError:
        pass


ARRAYISH = st.fixed_dictionaries({
    "dtype": st.sampled_from(["<f4", "<f8", "<i4", "|u1", ">f4", "O", "<U3"]) | st.lists(st.integers(-2**63, 2**63), max_size=2)
             | st.dictionaries(st.text(max_size=2), st.integers(-9, 9), max_size=2) | st.integers(-2**63, 2**63),
    "shape": st.lists(st.integers(-2, 2**40), max_size=5) | st.integers(-2**63, 2**63) | st.text(max_size=3),
    "data": st.binary(max_size=80) | st.text(max_size=5),
})


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(field=st.sampled_from(["ir", "pose_true", "cells", "logodds", "origin", "observed"]), arr=ARRAYISH,
       encoding=st.sampled_from([codec.encoding_of(m) for m in (Scan, IsmPatch, MapSnapshot)]))
def test_fuzz_array_fields_raise_decode_error_only(field, arr, encoding):
    payload, _ = codec.encode(scan())
    body = msgpack.unpackb(payload)
    body[field] = arr
    try:
        codec.decode(msgpack.packb(body, use_bin_type=True), encoding)
    except DecodeError:
        pass


def test_out_of_range_integers_are_refused_not_wrapped():
    payload, encoding = codec.encode(samples()[1])
    body = msgpack.unpackb(payload)
    body["cells"] = {"dtype": "<i8", "shape": [1, 2], "data": np.array([[2**32 + 5, 0]], "<i8").tobytes()}
    body["logodds"] = {"dtype": "<f4", "shape": [1], "data": np.zeros(1, "<f4").tobytes()}
    with pytest.raises(DecodeError, match="outside the range"):
        codec.decode(msgpack.packb(body, use_bin_type=True), encoding)


def test_bytes_travel_as_bin_and_a_str_is_refused_for_them():
    msg = samples()[-2]
    payload, encoding = codec.encode(msg)
    body = msgpack.unpackb(payload, raw=False)
    assert body["model"] == msg.model and b"\xc4" + bytes([len(msg.model)]) + msg.model in payload  # bin 8
    body["model"] = "onnx bytes"
    with pytest.raises(DecodeError, match="model"):
        codec.decode(msgpack.packb(body, use_bin_type=True), encoding)


def test_strict_types_refuse_strings_for_numbers():
    payload, encoding = codec.encode(Progress(robot="k3", node="grid", seq=3))
    body = msgpack.unpackb(payload)
    body["seq"] = "3"
    with pytest.raises(DecodeError):
        codec.decode(msgpack.packb(body), encoding)
