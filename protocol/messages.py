"""Messages exchanged between actuator_node and controller_node.

One pydantic model per message. Every model is frozen, forbids unknown
fields, carries ``schema_version`` (must equal :data:`PROTOCOL_VERSION`) and a
``kind`` string that names it on the wire. Floats must be finite. Vectors and
matrices are plain lists of floats on the wire; numpy arrays are accepted on
construction and :meth:`ProtocolMessage.array` converts a field back.

Units are SI. Commands and their steps are in the command's own unit
(radians for the steering case study).

Nothing here describes the actuator's internals: the actuator discloses its
range ``U_a``, its dc gain if it is not unit, and, per request, the error-set
half-widths; never its model or its state. See ``docs/protocol.md``.
"""

from __future__ import annotations

import enum
from typing import Annotated, Any, Literal, Optional, Union

import numpy as np
from pydantic import (
    AllowInfNan,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StringConstraints,
    field_validator,
    model_serializer,
    model_validator,
)
from pydantic_core import PydanticCustomError

from .constants import (
    DEFAULT_CONTROLLER_ID,
    ID_PATTERN,
    MAX_ID_LENGTH,
    MAX_INDEX,
    MAX_INPUTS,
    MAX_INTERSAMPLE_CELLS,
    MAX_OFFERS,
    MAX_STATES,
    MAX_SUPPLIERS,
    MAX_TEXT_LENGTH,
    PROTOCOL_VERSION,
)


class ErrorCode(enum.StrEnum):
    """Why a message was refused; carried by :class:`ErrorReply`."""

    BAD_ENCODING = "BAD_ENCODING"
    """Not msgpack, or not a msgpack map."""
    BAD_SCHEMA_VERSION = "BAD_SCHEMA_VERSION"
    """``schema_version`` missing or not :data:`PROTOCOL_VERSION`."""
    BAD_FIELDS = "BAD_FIELDS"
    """A field is missing, unknown, or of the wrong type."""
    BAD_DIMENSIONS = "BAD_DIMENSIONS"
    """Vector or matrix sizes wrong or inconsistent."""
    NOT_FINITE = "NOT_FINITE"
    """A float is NaN or infinite."""
    BAD_VALUE = "BAD_VALUE"
    """A value is out of its range (sign, bounds, pattern, enum)."""
    TOO_LARGE = "TOO_LARGE"
    """The payload exceeds the size limit."""
    UNKNOWN_KIND = "UNKNOWN_KIND"
    """``kind`` missing, unknown, or not the one expected here."""
    INTERNAL = "INTERNAL"
    """The responder failed; details stay on its side."""
    INFEASIBLE = "INFEASIBLE"
    """The request is well formed but cannot be served (e.g. no error set)."""
    BUSY = "BUSY"
    """The responder's queue for this requester (or in total) is full: retry later, with backoff."""
    FORBIDDEN = "FORBIDDEN"
    """The request needs a contract session it does not prove (missing or wrong ``auth``)."""
    CONFLICT = "CONFLICT"
    """The request collides with a running loop or another controller's session."""
    LOOP_RUNNING = "LOOP_RUNNING"
    """The bench is running another controller's loop: retry once it has ended (with backoff)."""
    UNKNOWN_CONTRACT = "UNKNOWN_CONTRACT"
    """The acceptance names no reply this actuator process sent (it was restarted since, or the
    terms differ): ask for the error sets again and accept the new reply."""


# ---------------------------------------------------------------- field types


def _listify(value: Any) -> Any:
    """Turn a numpy array (or a list of them: matrix rows) into nested lists; leave anything else."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list) and any(isinstance(v, np.ndarray) for v in value):
        return [v.tolist() if isinstance(v, np.ndarray) else v for v in value]
    return value


Finite = Annotated[float, Strict(), AllowInfNan(False)]
NonNegative = Annotated[Finite, Field(ge=0.0)]
Positive = Annotated[Finite, Field(gt=0.0)]
Index = Annotated[int, Strict(), Field(ge=0, le=MAX_INDEX)]
Identifier = Annotated[
    str,
    Strict(),
    StringConstraints(min_length=1, max_length=MAX_ID_LENGTH, pattern=ID_PATTERN),
]
Text = Annotated[str, Strict(), StringConstraints(max_length=MAX_TEXT_LENGTH)]
Flag = Annotated[bool, Strict()]

StateVector = Annotated[
    list[Finite], Field(min_length=1, max_length=MAX_STATES)
]
InputVector = Annotated[
    list[Finite], Field(min_length=1, max_length=MAX_INPUTS)
]
NonNegStateVector = Annotated[
    list[NonNegative], Field(min_length=1, max_length=MAX_STATES)
]
NonNegInputVector = Annotated[
    list[NonNegative], Field(min_length=1, max_length=MAX_INPUTS)
]
StepBox = Annotated[
    list[Positive], Field(min_length=1, max_length=MAX_INPUTS)
]
Row = Annotated[
    list[Finite], Field(min_length=1, max_length=MAX_STATES)
]
Matrix = Annotated[
    list[Row], Field(min_length=1, max_length=MAX_STATES)
]


def _dimension_error(text: str) -> PydanticCustomError:
    return PydanticCustomError("bad_dimensions", text)


def _value_error(text: str) -> PydanticCustomError:
    return PydanticCustomError("bad_value", text)


def _check_length(name: str, values: list, expected: int, what: str) -> None:
    if len(values) != expected:
        raise _dimension_error(
            f"{name} has {len(values)} entries, expected {expected} ({what})"
        )


def _check_channel(A_p: list, B_p: list, m: int, what: str) -> None:
    """The plant's input channel of a request: A_p square (n_p x n_p), B_p n_p x m (``what``
    names where m comes from)."""
    n_p = len(A_p)
    for i, row in enumerate(A_p):
        _check_length(f"A_p[{i}]", row, n_p, "A_p must be square")
    _check_length("B_p", B_p, n_p, "rows of A_p")
    for i, row in enumerate(B_p):
        _check_length(f"B_p[{i}]", row, m, what)


def _omit_none(data: dict, *names: str) -> dict:
    """Leave the optional fields ``names`` out of the wire form when they are None: a message that
    does not use them keeps the bytes (and the content hash) it had before they existed."""
    for name in names:
        if data.get(name, 0) is None:
            data.pop(name)
    return data


Auth = Annotated[str, Strict(), StringConstraints(min_length=32, max_length=64, pattern=r"^[0-9a-f]+$")]
"""A session credential or message tag, lowercase hex (see :mod:`protocol.auth`)."""

# ------------------------------------------------------------------ messages


class ProtocolMessage(BaseModel):
    """Base of every message: frozen, no unknown fields, versioned."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    schema_version: Annotated[int, Strict()] = PROTOCOL_VERSION

    @model_validator(mode="before")
    @classmethod
    def _accept_numpy(cls, data: Any) -> Any:
        """Constructors take numpy arrays; the wire holds lists. One pass per message, not one
        Python call per field: this runs on every decode."""
        if isinstance(data, dict):
            for key, value in data.items():
                if isinstance(value, (np.ndarray, list)):
                    fixed = _listify(value)
                    if fixed is not value:
                        return {k: _listify(v) for k, v in data.items()}
        return data

    @field_validator("schema_version")
    @classmethod
    def _check_version(cls, value: int) -> int:
        if value != PROTOCOL_VERSION:
            raise PydanticCustomError(
                "bad_schema_version",
                f"schema_version {value} is not supported; "
                f"this side speaks version {PROTOCOL_VERSION}",
            )
        return value

    def array(self, field: str) -> np.ndarray:
        """Return a vector or matrix field as a new float64 array.

        Parameters
        ----------
        field : str
            Name of a list-valued field, e.g. ``"A_p"`` or ``"W_x"``.

        Returns
        -------
        numpy.ndarray
            1-D for vectors, 2-D for matrices.
        """
        value = getattr(self, field)
        if not isinstance(value, list):
            raise TypeError(f"{type(self).__name__}.{field} is not a vector or matrix")
        return np.array(value, dtype=np.float64)




class Offer(BaseModel):
    """One entry of an actuator's menu: it answers error-set requests for exactly this T_s and
    Delta U = {|du_j| <= du_max_j} (see ``ActuatorDeclaration.menu``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    ts: Positive
    du_max: StepBox


class ActuatorDeclaration(ProtocolMessage):
    """The actuator announces itself, its achievable range U_a and, if not unit, its dc gain.

    ``U_a = {u : u_min <= u <= u_max}`` elementwise, in command units.

    ``dc_gain`` (optional, m nonzero finite floats) declares a diagonal dc gain
    K_a = diag(dc_gain) from command to plant input (plant-input unit per command unit): at
    steady state u_p = K_a u, and the controller models the plant input as K_a u (B_p K_a in (5)).
    ``None`` (the default) is the paper's unit dc gain; it is then left out of the encoding
    altogether, so a unit-gain declaration has the same bytes as before the field existed.

    ``menu`` (optional) is disclosure control: the only (T_s, Delta U) pairs this actuator
    answers. A request for anything else is refused with ``BAD_VALUE``; the controller's
    negotiation then walks down the menu instead of shrinking Delta U freely. ``None`` (default,
    left out of the encoding): any T_s and Delta U are answered.
    """

    kind: Literal["actuator_declaration"] = "actuator_declaration"
    actuator_id: Identifier
    protocol_version: Annotated[int, Strict(), Field(ge=1)] = PROTOCOL_VERSION
    n_inputs: Annotated[int, Strict(), Field(ge=1, le=MAX_INPUTS)]
    u_min: InputVector
    u_max: InputVector
    dc_gain: Optional[InputVector] = None
    menu: Optional[Annotated[list["Offer"], Field(min_length=1, max_length=MAX_OFFERS)]] = None

    @model_validator(mode="after")
    def _check(self) -> "ActuatorDeclaration":
        _check_length("u_min", self.u_min, self.n_inputs, "n_inputs")
        _check_length("u_max", self.u_max, self.n_inputs, "n_inputs")
        for j, (lo, hi) in enumerate(zip(self.u_min, self.u_max)):
            if not lo < hi:
                raise _value_error(f"u_min[{j}] = {lo!r} must be < u_max[{j}] = {hi!r}")
        if self.dc_gain is not None:
            _check_length("dc_gain", self.dc_gain, self.n_inputs, "n_inputs")
            for j, k in enumerate(self.dc_gain):
                if k == 0.0:
                    raise _value_error(f"dc_gain[{j}] must be nonzero (K_a = diag(dc_gain) is invertible)")
        for i, offer in enumerate(self.menu or ()):
            _check_length(f"menu[{i}].du_max", offer.du_max, self.n_inputs, "n_inputs")
        return self

    @model_serializer(mode="wrap")
    def _omit_unit_gain(self, handler):
        """Leave ``dc_gain`` out when it is None (unit gain) and ``menu`` when there is none: the
        wire form of such a declaration, and its content hash, stay those of protocol version 1
        without the fields."""
        return _omit_none(handler(self), "dc_gain", "menu")

    @property
    def gain(self) -> np.ndarray:
        """The k_j of K_a = diag(k) as a float64 array: ``dc_gain``, or ones for unit gain."""
        return np.ones(self.n_inputs) if self.dc_gain is None else self.array("dc_gain")


class ErrorSetRequest(ProtocolMessage):
    """The controller asks for the error sets of a command-step box.

    Delta U = {du : |du_j| <= du_max_j}; the plant's continuous-time input
    channel dx_p/dt = A_p x_p + B_p u_p and the sampling period ``ts`` are
    needed because eqs. (10)-(11) of the paper contain e^{A_p t} B_p.
    """

    kind: Literal["error_set_request"] = "error_set_request"
    request_id: Identifier
    du_max: StepBox
    ts: Positive
    A_p: Matrix
    B_p: Matrix
    #: ask also for the inter-sample bounds, one row per cell of this many equal cells of [0, T_s]
    #: (docs/math.md, "Constraints between samples"); None (omitted on the wire): the paper's sets only
    intersample: Optional[Annotated[int, Strict(), Field(ge=1, le=MAX_INTERSAMPLE_CELLS)]] = None

    @model_validator(mode="after")
    def _check(self) -> "ErrorSetRequest":
        _check_channel(self.A_p, self.B_p, len(self.du_max), "entries of du_max")
        return self

    @field_validator("intersample", mode="before")
    @classmethod
    def _no_bool(cls, v):
        if isinstance(v, bool):   # msgpack true is not a number of cells
            raise PydanticCustomError("int_type", "Input should be a valid integer (got a boolean)")
        return v

    def model_dump(self, **kwargs) -> dict:
        """The wire form, without ``intersample`` when it is None: a paper request keeps its bytes.
        (Not a wrap serializer: that would turn a mutated NaN into None before the re-validation
        of :func:`protocol.codec.encode` can name it.)"""
        return _omit_none(super().model_dump(**kwargs), "intersample")

    @property
    def n_states(self) -> int:
        """Plant state dimension n_p."""
        return len(self.A_p)

    @property
    def n_inputs(self) -> int:
        """Number of commands m."""
        return len(self.du_max)


class ErrorSetReply(ProtocolMessage):
    """The actuator's answer: half-widths of the boxes W_x and W_u.

    W_x = {w : |w_i| <= W_x_i} (plant-state units), W_u = {w : |w_j| <= W_u_j}
    (command units). ``W_x_paper`` is the paper's looser bound (16a), for
    comparison only; ``truncation`` is the number of impulse-response terms
    summed and ``tail_bound`` bounds what the omitted tail can add (already
    included in ``W_x`` and ``W_u``). ``issuer_tag`` is the actuator's tag on (du_max, ts, W_x,
    W_u) (:func:`protocol.auth.issuer_tag`), which an acceptance repeats.
    """

    kind: Literal["error_set_reply"] = "error_set_reply"
    request_id: Identifier
    du_max: StepBox
    ts: Positive
    W_x: NonNegStateVector
    W_u: NonNegInputVector
    W_x_paper: Optional[NonNegStateVector] = None
    truncation: Annotated[int, Strict(), Field(ge=0, le=MAX_INDEX)]
    tail_bound: NonNegative
    issuer_tag: Optional[Auth] = None
    #: inter-sample bounds (requests with ``intersample``): row c bounds |w_x(k, tau)| and the plant
    #: input's distance from the segment between v(k) and u(k) for tau in cell c of [0, T_s]
    W_x_inter: Optional[Annotated[list[NonNegStateVector], Field(min_length=1, max_length=MAX_INTERSAMPLE_CELLS)]] = None
    W_u_inter: Optional[Annotated[list[NonNegInputVector], Field(min_length=1, max_length=MAX_INTERSAMPLE_CELLS)]] = None

    @model_validator(mode="after")
    def _check(self) -> "ErrorSetReply":
        _check_length("W_u", self.W_u, len(self.du_max), "entries of du_max")
        if self.W_x_paper is not None:
            _check_length("W_x_paper", self.W_x_paper, len(self.W_x), "entries of W_x")
        if (self.W_x_inter is None) != (self.W_u_inter is None):
            raise ValueError("W_x_inter and W_u_inter come together (both or neither)")
        if self.W_x_inter is not None:
            _check_length("W_u_inter", self.W_u_inter, len(self.W_x_inter), "rows of W_x_inter")
            for c, (rx, ru) in enumerate(zip(self.W_x_inter, self.W_u_inter)):
                _check_length(f"W_x_inter[{c}]", rx, len(self.W_x), "entries of W_x")
                _check_length(f"W_u_inter[{c}]", ru, len(self.du_max), "entries of du_max")
        return self

    @model_serializer(mode="wrap")
    def _omit(self, handler):
        return _omit_none(handler(self), "issuer_tag", "W_x_inter", "W_u_inter")

    def answers(self, request: ErrorSetRequest) -> bool:
        """Tell whether this reply belongs to ``request`` and fits its sizes."""
        return (
            self.request_id == request.request_id
            and self.du_max == request.du_max
            and self.ts == request.ts
            and len(self.W_x) == request.n_states
            and (request.intersample is None or (self.W_x_inter is not None
                                                 and len(self.W_x_inter) == request.intersample))
        )


class ContractAcceptance(ProtocolMessage):
    """The controller's decision on the contract (Delta U, T_s) => (W_x, W_u).

    ``contract_id`` is meant to be ``protocol.codec.content_hash(reply)`` of
    the :class:`ErrorSetReply` being decided on. ``controller_id`` names the controller the
    contract is for (default ``controller``): the actuator holds one contract per controller, and
    an accepted contract opens that controller's session (:class:`ContractAck`). ``issuer_tag``
    is the reply's, which proves to the actuator that it declared these sets.
    """

    kind: Literal["contract_acceptance"] = "contract_acceptance"
    contract_id: Identifier
    du_max: StepBox
    ts: Positive
    W_x: NonNegStateVector
    W_u: NonNegInputVector
    accepted: Flag
    controller_id: Optional[Identifier] = None
    issuer_tag: Optional[Auth] = None

    @model_validator(mode="after")
    def _check(self) -> "ContractAcceptance":
        _check_length("W_u", self.W_u, len(self.du_max), "entries of du_max")
        return self

    @model_serializer(mode="wrap")
    def _omit(self, handler):
        return _omit_none(handler(self), "controller_id", "issuer_tag")

    @property
    def owner(self) -> str:
        """The controller this contract is for (``controller`` when the field is left out)."""
        return self.controller_id or DEFAULT_CONTROLLER_ID


class ContractAck(ProtocolMessage):
    """The actuator confirms (or refuses) a :class:`ContractAcceptance`.

    On an accepted contract ``session_key`` is the secret of the session it opens (64 hex
    digits). It travels in this reply only, which Zenoh routes to the querier alone; the
    controller proves with it that a loop start, a command or a report request is its own, and
    checks with it that a plant state comes from the bench (:mod:`protocol.auth`).
    """

    kind: Literal["contract_ack"] = "contract_ack"
    contract_id: Identifier
    accepted: Flag
    message: Text = ""
    session_key: Optional[Auth] = None

    @model_serializer(mode="wrap")
    def _omit(self, handler):
        return _omit_none(handler(self), "session_key")


class PlantState(ProtocolMessage):
    """The bench publishes the plant state x_p at sampling instant k.

    ``u_held`` echoes the command that was held over the period that ended at k, i.e. v(k) =
    u(k-1) as really applied: the controller's own command, or the previous one if its command
    was lost, late or rejected (then Delta u = 0, which every contract allows).

    ``auth`` tags the state with the loop's session key (:func:`protocol.auth.state_tag`), so
    the controller acts only on states of its own bench loop. ``realtime`` is set on the state
    at k = 0 (the reply to ``bench/reset``) only: True when the bench advances on the wall clock,
    False in lockstep (then every state's k is exactly one more than the last).
    """

    kind: Literal["plant_state"] = "plant_state"
    loop_id: Identifier
    seq: Index
    k: Index
    t: Finite
    x_p: StateVector
    u_held: Optional[InputVector] = None
    auth: Optional[Auth] = None
    realtime: Optional[Flag] = None

    @model_serializer(mode="wrap")
    def _omit(self, handler):
        return _omit_none(handler(self), "auth", "realtime")

    def as_array(self) -> np.ndarray:
        """Return ``x_p`` as a float64 array."""
        return self.array("x_p")


class Command(ProtocolMessage):
    """The controller sends the command u(k) for sampling instant k.

    ``auth`` tags it with the loop's session key (:func:`protocol.auth.command_tag`): the bench
    applies only commands of the loop's owner, with ``seq`` above every one it has seen.
    """

    kind: Literal["command"] = "command"
    loop_id: Identifier
    seq: Index
    k: Index
    u: InputVector
    auth: Optional[Auth] = None

    @model_serializer(mode="wrap")
    def _omit(self, handler):
        return _omit_none(handler(self), "auth")

    def as_array(self) -> np.ndarray:
        """Return ``u`` as a float64 array."""
        return self.array("u")


class ErrorReply(ProtocolMessage):
    """Sent instead of the expected reply when a request is refused."""

    kind: Literal["error_reply"] = "error_reply"
    code: ErrorCode
    message: Text
    request_id: Optional[Identifier] = None


class LoopStart(ProtocolMessage):
    """The controller asks the bench to start (or report on) closed loop ``loop_id``.

    Sent as the payload of a query on ``bench/reset`` (the reply is the :class:`PlantState` at
    k = 0, the bench at rest) or on ``bench/report`` (the reply is a :class:`BenchReport`).
    Both need the session of ``controller_id``: ``auth`` is
    :func:`protocol.auth.request_tag` of the purpose and the loop id under its session key.
    """

    kind: Literal["loop_start"] = "loop_start"
    loop_id: Identifier
    controller_id: Optional[Identifier] = None
    auth: Optional[Auth] = None

    @model_serializer(mode="wrap")
    def _omit(self, handler):
        return _omit_none(handler(self), "controller_id", "auth")

    @property
    def owner(self) -> str:
        """The controller whose session this request claims (``controller`` by default)."""
        return self.controller_id or DEFAULT_CONTROLLER_ID


#: the longest transition a switch-bounds request may ask for (samples after the switch). The reply
#: has steps + 1 rows, and every decoder reads at most 64 entries per array (protocol.codec), so 63
#: (the switching design asks for 60: controller_node.design.switching.MAX_DWELL)
MAX_SWITCH_STEPS = 63


class SwitchBoundsRequest(ProtocolMessage):
    """The controller asks how large the prediction error can be right after it switches from
    contract Delta U_from to contract Delta U_to (issue 9; docs/math.md, "Switching contracts").

    The error remembers past steps (w_x(k) = sum_t H_t Delta u(k - t)), so for s samples after a
    switch to a smaller Delta U the target contract's W_x does not hold yet. The actuator answers
    with the bounds W_x^(s), W_u^(s) for s = 0 .. ``steps``. The plant channel and T_s are those of
    :class:`ErrorSetRequest`.
    """

    kind: Literal["switch_bounds_request"] = "switch_bounds_request"
    request_id: Identifier
    du_from: StepBox
    du_to: StepBox
    ts: Positive
    A_p: Matrix
    B_p: Matrix
    steps: Annotated[int, Strict(), Field(ge=0, le=MAX_SWITCH_STEPS)]

    @model_validator(mode="after")
    def _check(self) -> "SwitchBoundsRequest":
        _check_length("du_from", self.du_from, len(self.du_to), "entries of du_to")
        _check_channel(self.A_p, self.B_p, len(self.du_to), "entries of du_to")
        return self


class SwitchBoundsReply(ProtocolMessage):
    """The actuator's transition bounds: ``W_x[s]``, ``W_u[s]`` are half-widths of the boxes that
    contain w_x(k0 + s), w_u(k0 + s) for a switch at k0 from ``du_from`` to ``du_to``, s = 0 ..
    steps (same units as :class:`ErrorSetReply`). ``W_x_to``, ``W_u_to`` are the target
    contract's own W (the limit as s grows). Every s > steps is bounded by the larger of the last
    row and ``W_x_to``, ``W_u_to`` (the true bound is monotone in s: decreasing after a switch to a
    smaller Delta U, increasing towards W_to after a switch to a larger one)."""

    kind: Literal["switch_bounds_reply"] = "switch_bounds_reply"
    request_id: Identifier
    du_from: StepBox
    du_to: StepBox
    ts: Positive
    W_x: Annotated[list[NonNegStateVector], Field(min_length=1, max_length=MAX_SWITCH_STEPS + 1)]
    W_u: Annotated[list[NonNegInputVector], Field(min_length=1, max_length=MAX_SWITCH_STEPS + 1)]
    W_x_to: NonNegStateVector
    W_u_to: NonNegInputVector

    @model_validator(mode="after")
    def _check(self) -> "SwitchBoundsReply":
        _check_length("W_u", self.W_u, len(self.W_x), "entries of W_x (one per step)")
        n, m = len(self.W_x_to), len(self.du_to)
        _check_length("du_from", self.du_from, m, "entries of du_to")
        _check_length("W_u_to", self.W_u_to, m, "entries of du_to")
        for s, (wx, wu) in enumerate(zip(self.W_x, self.W_u)):
            _check_length(f"W_x[{s}]", wx, n, "entries of W_x_to")
            _check_length(f"W_u[{s}]", wu, m, "entries of du_to")
        return self

    def answers(self, request: SwitchBoundsRequest) -> bool:
        """Tell whether this reply belongs to ``request`` and fits its sizes."""
        return (self.request_id == request.request_id and self.du_from == request.du_from
                and self.du_to == request.du_to and self.ts == request.ts
                and len(self.W_x) == request.steps + 1 and len(self.W_x_to) == len(request.A_p))


class ContractQuery(ProtocolMessage):
    """Which contract does the actuator hold for ``controller_id``? (payload of ``contract/current``;
    an empty payload asks for the default controller id ``controller``)."""

    kind: Literal["contract_query"] = "contract_query"
    controller_id: Identifier


class BenchReport(ProtocolMessage):
    """The bench's verdict on a closed loop: aggregate constraint checks of the TRUE cascade.

    The bench stands in for the test rig of the physical system. It reports counts and maxima of
    |quantity| / limit over the run (outputs, then inputs, in the case file's order), never a
    trajectory or any value of the actuator state. Latencies are from publishing a state to
    receiving the command for it, in seconds. ``foreign_commands`` counts commands for this
    loop that did not carry its session's tag (another peer's) and were never applied;
    ``deadline_misses`` counts real-time periods the bench started late by more than a tenth of
    T_s.
    """

    kind: Literal["bench_report"] = "bench_report"
    loop_id: Identifier
    steps: Index
    violations: Index
    max_constraint_ratio: NonNegative
    intersample_max_ratio: NonNegative
    max_ratio_by_quantity: Annotated[list[NonNegative], Field(max_length=MAX_STATES)]
    intersample_ratio_by_quantity: Annotated[list[NonNegative], Field(max_length=MAX_STATES)]
    stale_commands: Index = 0
    missing_commands: Index = 0
    contract_breaches: Index = 0
    controller_lost: Flag = False
    latency_median: NonNegative = 0.0
    latency_p99: NonNegative = 0.0
    foreign_commands: Index = 0
    deadline_misses: Index = 0


class SupplierTerms(BaseModel):
    """One supplier's part of a composite contract: its id, the plant input channels it drives and
    its error-set reply exactly as it sent it (the bench hashes it and asks the supplier whether it
    holds that contract)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    supplier_id: Identifier
    inputs: Annotated[list[Annotated[int, Strict(), Field(ge=0, lt=MAX_INPUTS)]],
                      Field(min_length=1, max_length=MAX_INPUTS)]
    reply: ErrorSetReply


class CompositeAcceptance(ProtocolMessage):
    """The controller opens its session on the bench of a composite plant (payload of the bench's
    ``contract`` queryable). ``parts`` are the suppliers' replies the controller accepted with each
    supplier. The bench checks every part against the supplier itself (``contract/current`` for
    ``controller_id`` must name ``content_hash(reply)``), so the Delta U it enforces per channel is
    the one each supplier agreed: nobody can make the bench enforce a Delta U that no supplier holds."""

    kind: Literal["composite_acceptance"] = "composite_acceptance"
    ts: Positive
    parts: Annotated[list[SupplierTerms], Field(min_length=1, max_length=MAX_SUPPLIERS)]
    controller_id: Optional[Identifier] = None

    @model_validator(mode="after")
    def _check(self) -> "CompositeAcceptance":
        seen: set[int] = set()
        for p in self.parts:
            if len(p.reply.du_max) != len(p.inputs):
                raise ValueError(f"part {p.supplier_id}: {len(p.reply.du_max)} du_max entries for "
                                 f"{len(p.inputs)} input(s)")
            if seen & set(p.inputs) or len(set(p.inputs)) != len(p.inputs):
                raise ValueError(f"part {p.supplier_id}: an input channel appears twice")
            seen |= set(p.inputs)
        return self

    @property
    def owner(self) -> str:
        return self.controller_id or DEFAULT_CONTROLLER_ID


MESSAGE_TYPES: dict[str, type[ProtocolMessage]] = {
    cls.model_fields["kind"].default: cls
    for cls in (
        ActuatorDeclaration,
        ErrorSetRequest,
        ErrorSetReply,
        ContractAcceptance,
        ContractAck,
        PlantState,
        Command,
        ErrorReply,
        LoopStart,
        ContractQuery,
        BenchReport,
        SwitchBoundsRequest,
        SwitchBoundsReply,
        CompositeAcceptance,
    )
}
"""Every message class, by its ``kind``."""

Message = Annotated[
    Union[
        ActuatorDeclaration,
        ErrorSetRequest,
        ErrorSetReply,
        ContractAcceptance,
        ContractAck,
        PlantState,
        Command,
        ErrorReply,
        LoopStart,
        ContractQuery,
        BenchReport,
        SwitchBoundsRequest,
        SwitchBoundsReply,
        CompositeAcceptance,
    ],
    Field(discriminator="kind"),
]
"""Any message, discriminated by ``kind`` (for pydantic ``TypeAdapter``)."""
