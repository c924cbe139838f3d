"""The envelope and the headers survive anything and reject it by name.

Inputs are random bytes, or valid messages made by the project's encoders then mutated by
benchmarks/fuzz_inputs.py's operators with their choices drawn by hypothesis (so a failure shrinks
to its simplest input), and benchmarks/bench_fuzz.py's oracle judges them: an accepted message
must re-encode to the same header, a rejected one must raise a WireError whose reason is a known
one. Where a mutation must be rejected (a truncated message, a wrong envelope field, a wrong
header field, NaN, a document of millions of objects) the test says which reason. The payloads'
decoders are tests/test_fuzz_payloads.py's, the vehicle's tests/test_fuzz_vehicle.py's; the
number of examples is the "v2i" profile's (tests/conftest.py).
"""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from benchmarks.bench_fuzz import REASONS, receive
from benchmarks.fuzz_inputs import (
    HOSTILE,
    REMOVE,
    at,
    mutate_header,
    mutate_message,
    nudges,
    pack,
    placed,
    places,
    seeds,
    unpack,
)
from shared.wire import WireError, decode_message
from tests.fuzzing import Drawn, peak_bytes

KINDS = ("bev", "meta", "heartbeat", "tile")
ANY = REASONS | {"accepted"}
# the reason a receiver gives when this envelope field alone is wrong (docs/PROTOCOL.md 7)
ENVELOPE_REASONS = {"v": "bad_version", "type": "bad_type", "header": "bad_header", "payload": "bad_payload"}


def same(a: object, b: object) -> bool:
    """Equal and of the same type (True is not 1 on the wire, nor 2.0 the int 2)."""
    return type(a) is type(b) and a == b


# ---------------------------------------------------------------------------- any bytes


@given(st.binary(max_size=4096))
def test_random_bytes_are_rejected_by_name(data: bytes) -> None:
    assert receive(data) in ANY


@given(st.sampled_from(KINDS), st.data())
def test_a_mutated_message_is_valid_or_rejected_by_name(kind: str, data: st.DataObject) -> None:
    c = Drawn(data)
    assert receive(mutate_message(c, c.pick(seeds()[kind]))) in ANY


@given(st.sampled_from(KINDS), st.data())
def test_a_truncated_message_is_not_msgpack(kind: str, data: st.DataObject) -> None:
    message = data.draw(st.sampled_from(seeds()[kind]))
    assert receive(message[: data.draw(st.integers(0, len(message) - 1))]) == "not_msgpack"


# ---------------------------------------------------------------------------- the envelope


def envelope_outcome(kind: str, field: str, value: object) -> tuple[str, str]:
    """(what a receiver makes of a ``kind`` seed with ``value`` at ``field``, what it must make)."""
    env = unpack(seeds()[kind][0])
    outcome = receive(pack(placed(env, (field,), value)))
    if value is not REMOVE and same(value, env[field]):
        return outcome, "accepted"
    if field == "type" and value in KINDS:  # another kind's header and payload rules apply
        return outcome, outcome if outcome in ANY else "a known outcome"
    if (kind, field) == ("tile", "payload") and same(
        value, env[field] + b"\0"
    ):  # bytes after IEND: no part of a PNG
        return outcome, "accepted"
    if field == "auth":  # a map of known-good fields (extra keys ignored) is an unsigned message
        return outcome, outcome if outcome in {"accepted", "bad_header"} else "bad_header"
    return outcome, ENVELOPE_REASONS[field]


def test_every_envelope_field_with_every_wrong_value_is_rejected_for_that_field() -> None:
    for kind in KINDS:
        env = unpack(seeds()[kind][0])
        for field in (*ENVELOPE_REASONS, "auth"):
            for value in (*HOSTILE, *nudges(env[field]), REMOVE):
                outcome, expected = envelope_outcome(kind, field, value)
                assert outcome == expected, (kind, field, value)


@given(
    st.one_of(
        st.integers(min_value=-(2**63), max_value=2**64 - 1),
        st.floats(),
        st.text(max_size=8),
        st.binary(max_size=8),
        st.booleans(),
        st.none(),
    )
)
def test_only_version_2_is_read(version: object) -> None:
    outcome = receive(pack({**unpack(seeds()["heartbeat"][0]), "v": version}))
    assert outcome == ("accepted" if same(version, 2) else "bad_version")


@given(st.dictionaries(st.sampled_from(["key_id", "sig", "x"]), st.sampled_from(HOSTILE)))
def test_an_accepted_auth_is_unsigned_or_of_the_signed_shape(auth: dict) -> None:
    data = pack({**unpack(seeds()["heartbeat"][0]), "auth": auth})
    try:
        got = decode_message(data).auth
    except WireError as exc:
        assert exc.reason == "bad_header"
        return
    assert (got.key_id, got.sig) == (None, None) or (len(got.key_id), len(got.sig)) == (8, 64)


# ---------------------------------------------------------------------------- the headers


def test_every_header_field_with_every_wrong_value_is_rejected_as_a_bad_header() -> None:
    """Each place of each header, given every hostile value and each nudge of its own, or removed:
    the header is refused (bad_header) or what decodes is valid. Booleans are never numbers and
    floats are never NaN or infinite."""
    for kind in KINDS:
        seed = unpack(seeds()[kind][0])
        header = unpack(seed["header"])
        for path in places(header):
            for value in (*HOSTILE, *nudges(at(header, path)), *([REMOVE] if path else [])):
                data = pack({**seed, "header": pack(placed(header, path, value))})
                try:
                    decode_message(data)
                except WireError as exc:
                    assert exc.reason == "bad_header", (kind, path, value)
                else:
                    assert not isinstance(value, bool), (kind, path, value)
                    assert not (isinstance(value, float) and not math.isfinite(value)), (kind, path, value)
                assert receive(data) in ANY


@given(st.sampled_from(KINDS), st.data())
def test_a_mutated_header_is_a_bad_header_or_valid(kind: str, data: st.DataObject) -> None:
    c = Drawn(data)
    message = mutate_header(c, c.pick(seeds()[kind]))
    try:
        decode_message(message)
    except WireError as exc:
        assert exc.reason == "bad_header"
    assert receive(message) in ANY


@given(st.sampled_from(KINDS), st.sampled_from([math.nan, math.inf, -math.inf]), st.data())
def test_a_non_finite_float_anywhere_in_a_header_is_a_bad_header(
    kind: str, value: float, data: st.DataObject
) -> None:
    seed = unpack(seeds()[kind][0])
    header = unpack(seed["header"])
    path = data.draw(st.sampled_from([p for p in places(header) if isinstance(at(header, p), float)]))
    assert receive(pack({**seed, "header": pack(placed(header, path, value))})) == "bad_header"


def test_a_grid_whose_size_in_cells_overflows_is_a_bad_header() -> None:
    """Finite extents whose sum, or whose ratio to the resolution, is infinite: the header would
    decode to a grid whose (H, W) cannot be computed."""
    for kind in ("meta", "tile", "bev"):
        seed = unpack(seeds()[kind][0])
        header = unpack(seed["header"])
        for change in (
            {"front": 1e308, "rear": 1e308},
            {"left": 1e308, "right": 1e308},
            {"resolution": 5e-324},
        ):
            grid = {**header["grid"], **change}
            assert receive(pack({**seed, "header": pack({**header, "grid": grid})})) == "bad_header"


def test_a_document_of_millions_of_objects_is_refused_before_it_is_built() -> None:
    """8 MiB of nested empty arrays would unpack into ~8M Python objects (over 1 GB, seconds); the
    envelope and the header bound their arrays, maps and entries instead."""
    env = unpack(seeds()["heartbeat"][0])
    header = unpack(env["header"])
    for data in (
        pack({**env, "v": [[]] * 8_000_000}),  # one huge array
        pack({**env, "v": [[[]] * 200] * 200}),  # nested: no array long, but 40 000 of them
        pack({**env, "header": pack({**header, "stats": {str(i): None for i in range(500_000)}})}),
    ):
        assert peak_bytes(lambda d=data: decode_message(d)) < 4 << 20
        assert receive(data) in {"not_msgpack", "bad_header"}
