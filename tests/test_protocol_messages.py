"""Validation rules of protocol.messages, checked on direct construction."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from protocol.constants import MAX_INPUTS, MAX_STATES, PROTOCOL_VERSION
from protocol.messages import (
    MESSAGE_TYPES,
    ActuatorDeclaration,
    Command,
    ContractAcceptance,
    ContractAck,
    ErrorCode,
    ErrorReply,
    ErrorSetReply,
    ErrorSetRequest,
    PlantState,
    ProtocolMessage,
)

DU = [0.3 * math.pi / 180]


def request(**changes):
    fields = dict(
        request_id="req-1",
        du_max=DU,
        ts=0.3,
        A_p=[[-1.0, 0.5], [0.0, -2.0]],
        B_p=[[1.0], [0.5]],
    )
    fields.update(changes)
    return ErrorSetRequest(**fields)


def reply(**changes):
    fields = dict(
        request_id="req-1",
        du_max=DU,
        ts=0.3,
        W_x=[0.0178, 0.0240],
        W_u=[0.0041],
        W_x_paper=[0.02, 0.03],
        truncation=200,
        tail_bound=1e-12,
    )
    fields.update(changes)
    return ErrorSetReply(**fields)


def error_types(exc_info) -> list[str]:
    return [e["type"] for e in exc_info.value.errors()]


def test_every_message_has_kind_and_version():
    assert len(MESSAGE_TYPES) == 11 + 2 + 1      # + the switching pair, + composite_acceptance (composition)
    assert "composite_acceptance" in MESSAGE_TYPES
    for kind, cls in MESSAGE_TYPES.items():
        assert cls.model_fields["kind"].default == kind
        assert cls.model_fields["schema_version"].default == PROTOCOL_VERSION
        assert cls.model_config["frozen"] is True
        assert cls.model_config["extra"] == "forbid"


def test_no_actuator_internals_in_any_schema():
    # The actuator model and state stay private: no such field can exist.
    private = {"A_a", "B_a", "C_a", "D_a", "x_a", "delta_x_a", "omega_n", "zeta"}
    for cls in MESSAGE_TYPES.values():
        assert private.isdisjoint(cls.model_fields), cls.__name__


def test_valid_messages_build():
    ActuatorDeclaration(actuator_id="steering", n_inputs=1, u_min=[-0.5], u_max=[0.5])
    request()
    reply()
    reply(W_x_paper=None)
    ContractAcceptance(contract_id="a" * 64, du_max=DU, ts=0.3, W_x=[1, 2], W_u=[0], accepted=True)
    ContractAck(contract_id="c1", accepted=False, message="no")
    PlantState(loop_id="L", seq=0, k=0, t=0.0, x_p=[0.0, 0.0, 0.0])
    Command(loop_id="L", seq=3, k=3, u=[0.01])
    ErrorReply(code=ErrorCode.INFEASIBLE, message="no RCI set")
    ErrorReply(code="BAD_VALUE", message="x", request_id="r")


def test_frozen():
    msg = Command(loop_id="L", seq=0, k=0, u=[0.0])
    with pytest.raises(ValidationError):
        msg.seq = 1


def test_unknown_field_rejected():
    with pytest.raises(ValidationError) as info:
        Command(loop_id="L", seq=0, k=0, u=[0.0], x_a=[1.0])
    assert error_types(info) == ["extra_forbidden"]


@pytest.mark.parametrize("version", [0, 2, -1])
def test_wrong_schema_version_rejected(version):
    with pytest.raises(ValidationError) as info:
        Command(schema_version=version, loop_id="L", seq=0, k=0, u=[0.0])
    assert error_types(info) == ["bad_schema_version"]
    assert "version 1" in str(info.value)


def test_wrong_kind_rejected():
    with pytest.raises(ValidationError) as info:
        Command(kind="plant_state", loop_id="L", seq=0, k=0, u=[0.0])
    assert error_types(info) == ["literal_error"]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_rejected_naming_the_field(bad):
    with pytest.raises(ValidationError) as info:
        request(A_p=[[-1.0, bad], [0.0, -2.0]])
    (err,) = info.value.errors()
    assert err["type"] == "finite_number"
    assert err["loc"] == ("A_p", 0, 1)
    with pytest.raises(ValidationError) as info:
        PlantState(loop_id="L", seq=0, k=0, t=bad, x_p=[0.0])
    assert info.value.errors()[0]["loc"] == ("t",)


@pytest.mark.parametrize(
    "changes",
    [
        dict(A_p=[[-1.0, 0.5], [0.0]]),  # ragged
        dict(A_p=[[-1.0, 0.5]]),  # not square
        dict(B_p=[[1.0]]),  # too few rows
        dict(B_p=[[1.0, 2.0], [0.5, 1.0]]),  # columns != len(du_max)
        dict(A_p=[]),
        dict(du_max=[]),
        dict(du_max=[0.1] * (MAX_INPUTS + 1), B_p=[[1.0] * (MAX_INPUTS + 1)] * 2),
    ],
)
def test_request_dimensions(changes):
    with pytest.raises(ValidationError) as info:
        request(**changes)
    assert error_types(info)[0] in {"bad_dimensions", "too_short", "too_long"}


def test_request_size_limits():
    n = MAX_STATES
    ok = request(A_p=np.eye(n), B_p=np.ones((n, 1)))
    assert ok.n_states == n and ok.n_inputs == 1
    with pytest.raises(ValidationError):
        request(A_p=np.eye(n + 1), B_p=np.ones((n + 1, 1)))


@pytest.mark.parametrize(
    "changes", [dict(du_max=[0.0]), dict(du_max=[-0.1]), dict(ts=0.0), dict(ts=-0.3)]
)
def test_request_positive_values(changes):
    with pytest.raises(ValidationError) as info:
        request(**changes)
    assert error_types(info) == ["greater_than"]


def test_request_accepts_numpy_and_converts_back():
    A = np.array([[-1.0, 0.5], [0.0, -2.0]])
    msg = request(A_p=A, B_p=np.array([[1.0], [0.5]]), du_max=np.array(DU))
    assert type(msg.A_p) is list and type(msg.A_p[0][0]) is float
    np.testing.assert_array_equal(msg.array("A_p"), A)
    assert msg.array("B_p").shape == (2, 1)
    assert msg.array("A_p") is not msg.array("A_p")
    with pytest.raises(TypeError):
        msg.array("ts")


@pytest.mark.parametrize("bad", ["0.3", True, None, [0.3]])
def test_no_coercion_of_floats(bad):
    with pytest.raises(ValidationError) as info:
        request(ts=bad)
    assert error_types(info) == ["float_type"]


@pytest.mark.parametrize("bad", [1.0, "1", True, -1])
def test_indices_are_strict_non_negative_ints(bad):
    with pytest.raises(ValidationError):
        Command(loop_id="L", seq=bad, k=0, u=[0.0])


def test_declaration_range():
    with pytest.raises(ValidationError) as info:
        ActuatorDeclaration(actuator_id="s", n_inputs=1, u_min=[0.5], u_max=[0.5])
    assert error_types(info) == ["bad_value"]
    assert "u_min[0]" in str(info.value)
    with pytest.raises(ValidationError) as info:
        ActuatorDeclaration(actuator_id="s", n_inputs=2, u_min=[-1.0], u_max=[1.0])
    assert error_types(info) == ["bad_dimensions"]
    with pytest.raises(ValidationError):
        ActuatorDeclaration(actuator_id="s", n_inputs=0, u_min=[-1.0], u_max=[1.0])


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "has space", "é", "x" * 65])
def test_identifiers(bad):
    with pytest.raises(ValidationError) as info:
        ActuatorDeclaration(actuator_id=bad, n_inputs=1, u_min=[-1.0], u_max=[1.0])
    assert error_types(info)[0].startswith("string_")


def test_reply_checks():
    with pytest.raises(ValidationError) as info:
        reply(W_x=[-0.1, 0.0])
    assert error_types(info) == ["greater_than_equal"]
    with pytest.raises(ValidationError) as info:
        reply(W_u=[0.1, 0.1])
    assert error_types(info) == ["bad_dimensions"]
    with pytest.raises(ValidationError) as info:
        reply(W_x_paper=[0.1])
    assert error_types(info) == ["bad_dimensions"]
    with pytest.raises(ValidationError):
        reply(tail_bound=-1e-9)
    with pytest.raises(ValidationError):
        reply(truncation=-1)


def test_reply_answers_its_request():
    req = request()
    assert reply().answers(req)
    assert not reply(request_id="other").answers(req)
    assert not reply(ts=0.2).answers(req)
    assert not reply(W_x=[1.0], W_x_paper=None).answers(req)


def test_acceptance_dimensions():
    with pytest.raises(ValidationError) as info:
        ContractAcceptance(
            contract_id="c", du_max=DU, ts=0.3, W_x=[1.0], W_u=[0.0, 0.0], accepted=True
        )
    assert error_types(info) == ["bad_dimensions"]
    with pytest.raises(ValidationError):
        ContractAcceptance(contract_id="c", du_max=DU, ts=0.3, W_x=[1.0], W_u=[0.0], accepted=1)


def test_error_reply_code_and_text():
    with pytest.raises(ValidationError):
        ErrorReply(code="NOPE", message="x")
    with pytest.raises(ValidationError):
        ErrorReply(code=ErrorCode.INTERNAL, message="x" * 1025)
    assert ErrorReply(code="INTERNAL", message="x").code is ErrorCode.INTERNAL


def test_as_array_helpers():
    state = PlantState(loop_id="L", seq=1, k=1, t=0.3, x_p=np.array([1.0, 2.0, 3.0]))
    assert state.as_array().dtype == np.float64
    np.testing.assert_array_equal(state.as_array(), [1.0, 2.0, 3.0])
    cmd = Command(loop_id="L", seq=1, k=1, u=np.array([0.1]))
    np.testing.assert_array_equal(cmd.as_array(), [0.1])


def test_base_class():
    assert all(issubclass(cls, ProtocolMessage) for cls in MESSAGE_TYPES.values())


# ------------------------------------------------------------- declared dc gain (issue 7)

#: encode() of the case study's declaration before ActuatorDeclaration had a dc_gain field
VEHICLE_DECLARATION_HEX = (
    "87ae736368656d615f76657273696f6e01a46b696e64b46163747561746f725f6465636c61726174696f6eab6163"
    "747561746f725f6964a87374656572696e67b070726f746f636f6c5f76657273696f6e01a86e5f696e7075747301"
    "a5755f6d696e91cbbfe0000000000000a5755f6d617891cb3fe0000000000000"
)
VEHICLE_DECLARATION_HASH = "14f893ccf984ba8c79f7d1cc35f708fd46f04ec11ddea0c6fe7aef6e8dc9105d"


def declaration(**changes):
    fields = dict(actuator_id="steering", n_inputs=1, u_min=[-0.5], u_max=[0.5])
    fields.update(changes)
    return ActuatorDeclaration(**fields)


def test_unit_gain_declaration_bytes_unchanged():
    from protocol.codec import content_hash, decode, encode

    msg = declaration()
    assert msg.dc_gain is None
    assert encode(msg).hex() == VEHICLE_DECLARATION_HEX
    assert encode(msg, revalidate=False).hex() == VEHICLE_DECLARATION_HEX
    assert content_hash(msg) == VEHICLE_DECLARATION_HASH
    back = decode(bytes.fromhex(VEHICLE_DECLARATION_HEX), ActuatorDeclaration)
    assert back == msg and back.dc_gain is None
    np.testing.assert_array_equal(back.gain, [1.0])


@pytest.mark.parametrize("gain", [[2.5], [-0.5], [1e-3, 400.0]])
def test_declaration_round_trip_with_dc_gain(gain):
    import msgpack

    from protocol.codec import content_hash, decode, encode

    m = len(gain)
    msg = declaration(actuator_id="pump", n_inputs=m, u_min=[0.0] * m, u_max=[10.0] * m,
                      dc_gain=np.array(gain))
    assert msg.dc_gain == gain and type(msg.dc_gain[0]) is float
    data = encode(msg)
    assert msgpack.unpackb(data)["dc_gain"] == gain
    back = decode(data, ActuatorDeclaration)
    assert back == msg
    np.testing.assert_array_equal(back.gain, gain)
    assert content_hash(back) == content_hash(msg) != content_hash(declaration(n_inputs=m, u_min=[0.0] * m,
                                                                               u_max=[10.0] * m))


@pytest.mark.parametrize(
    "bad, pydantic_type, code",
    [
        ([0.0], "bad_value", ErrorCode.BAD_VALUE),
        ([-0.0], "bad_value", ErrorCode.BAD_VALUE),
        ([math.nan], "finite_number", ErrorCode.NOT_FINITE),
        ([math.inf], "finite_number", ErrorCode.NOT_FINITE),
        ([2.5, 2.5], "bad_dimensions", ErrorCode.BAD_DIMENSIONS),
        ([], "too_short", ErrorCode.BAD_DIMENSIONS),
        (["2.5"], "float_type", ErrorCode.BAD_FIELDS),
        (2.5, "list_type", ErrorCode.BAD_FIELDS),
    ],
)
def test_bad_dc_gain_refused_with_a_typed_error(bad, pydantic_type, code):
    import msgpack

    from protocol.codec import ProtocolError, decode

    with pytest.raises(ValidationError) as info:
        declaration(dc_gain=bad)
    assert error_types(info)[0] == pydantic_type
    assert "dc_gain" in str(info.value)
    wire = msgpack.unpackb(bytes.fromhex(VEHICLE_DECLARATION_HEX))
    wire["dc_gain"] = bad
    with pytest.raises(ProtocolError) as perr:
        decode(msgpack.packb(wire), ActuatorDeclaration)
    assert perr.value.code is code
    assert "dc_gain" in perr.value.message


def test_explicit_null_dc_gain_means_unit_gain():
    import msgpack

    from protocol.codec import decode, encode

    wire = msgpack.unpackb(bytes.fromhex(VEHICLE_DECLARATION_HEX))
    wire["dc_gain"] = None
    msg = decode(msgpack.packb(wire), ActuatorDeclaration)
    assert msg.dc_gain is None and encode(msg).hex() == VEHICLE_DECLARATION_HEX


def test_service_declares_and_controller_decodes_the_dc_gain(monkeypatch):
    """actuator_node.node.service builds the declaration from the model; controller_node.node.remote decodes
    it into negotiation.Declaration (the Zenoh query replaced by encode/decode of the same bytes)."""
    from types import SimpleNamespace

    from actuator_node.core.model import ActuatorModel
    from actuator_node.node.service import ActuatorService
    from controller_node.core.negotiation import Declaration
    from controller_node.node import remote
    from protocol.codec import decode, encode
    from protocol.keys import Keys

    unit = ActuatorModel.from_matrices([[-4.0]], [[4.0]], [[1.0]], None, [0.0], [10.0])
    pump = ActuatorModel.from_matrices([[-4.0]], [[4.0]], [[2.5]], None, [0.0], [10.0], dc_gain=[2.5])
    keys = Keys("cascade", "pump")
    for model, want in ((unit, None), (pump, [2.5])):
        from actuator_node.core.disclosure import Disclosure

        ns = SimpleNamespace(model=model, keys=keys, disclosure=Disclosure(),
                             _u_decl=(model.u_min.tolist(), model.u_max.tolist()))
        msg = ActuatorService._on_declaration(ns, b"")
        wire = encode(msg)
        assert msg.dc_gain == want and (b"dc_gain" in wire) == (want is not None)
        monkeypatch.setattr(remote, "query", lambda *a, _w=wire, **k: decode(_w, a[3]))
        port = remote.ZenohActuatorPort.__new__(remote.ZenohActuatorPort)
        port.session, port.keys, port.timeout, port.retries = None, keys, 1.0, 0
        d = port.declare()
        assert isinstance(d, Declaration)
        np.testing.assert_array_equal(d.u_min, [0.0])
        np.testing.assert_array_equal(d.u_max, [10.0])
        if want is None:
            assert d.dc_gain is None
        else:
            assert d.dc_gain.dtype == np.float64
            np.testing.assert_array_equal(d.dc_gain, want)
