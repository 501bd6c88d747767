"""Random cascades and shared fixtures for the tests (imported explicitly, not a conftest)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from actuator_node.core.model import ActuatorModel

ROOT = Path(__file__).resolve().parent.parent
CASE = ROOT / "cases" / "vehicle_steering.toml"
ACTUATOR = ROOT / "cases" / "steering_actuator.toml"


def random_stable(rng: np.random.Generator, n: int, slowest: float = 0.5, fastest: float = 8.0) -> np.ndarray:
    """A random Hurwitz matrix with eigenvalue real parts in [-fastest, -slowest]."""
    Qm, _ = np.linalg.qr(rng.normal(size=(n, n)))
    T = np.triu(rng.normal(size=(n, n)) * 0.5, 1)
    np.fill_diagonal(T, -rng.uniform(slowest, fastest, size=n))
    return Qm @ T @ Qm.T


def random_actuator(rng: np.random.Generator, n_a: int, m: int, with_D: bool = False) -> ActuatorModel:
    """Random stable actuator with unit dc gain (C rescaled so that C(-A^-1)B + D = I)."""
    A = random_stable(rng, n_a, 1.0, 10.0)
    B = rng.normal(size=(n_a, m))
    C = rng.normal(size=(m, n_a))
    D = rng.normal(size=(m, m)) * 0.2 if with_D else np.zeros((m, m))
    G = -np.linalg.solve(A, B)
    dc = C @ G
    C = (np.eye(m) - D) @ np.linalg.solve(dc, C)  # C G + D = (I - D) dc^-1 dc + D = I
    return ActuatorModel.from_matrices(A, B, C, D, -np.ones(m), np.ones(m))


def random_plant(rng: np.random.Generator, n_p: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """A random stable plant channel (A_p, B_p). The error sets do not need stability, but the
    simulation that checks them does: an unstable x_p grows until the difference
    x_p(k+1) - A_m x_p(k) that measures w_x is round-off."""
    A_p = random_stable(rng, n_p, 0.2, 6.0)
    B_p = rng.normal(size=(n_p, m)) * 2.0
    return A_p, B_p


def random_cs(seed: int, n_p: int, m: int, unstable: bool, ts: float = 0.2, w_frac: float = 0.05,
              du: float = 0.3):
    """Random plant with C_p = I, |y| <= 1, |u| <= 1, |Delta u| <= du; W_x a fraction of one
    step's effect. ``unstable`` moves the slowest mode into the right half plane. Returns the
    constraint set, Q, R and the equilibrium direction of output 0 (tests/test_implicit.py and
    benchmarks/bench_implicit.py use the same systems)."""
    from controller_node.core.constraints import Limits, constraint_set
    from controller_node.core.model import Plant

    rng = np.random.default_rng(seed)
    A = random_stable(rng, n_p, 0.3, 4.0)
    if unstable:
        A = A + np.eye(n_p) * (rng.uniform(0.3, 1.0) - float(np.max(np.linalg.eigvals(A).real)))
    B = rng.normal(size=(n_p, m))
    mdl = Plant.from_matrices(A, B, np.eye(n_p), np.zeros((n_p, m))).sampled(ts).incremental()
    lim = Limits.from_bounds(n_p, n_p, m, y_min=-np.ones(n_p), y_max=np.ones(n_p),
                             u_min=-np.ones(m), u_max=np.ones(m))
    wx = w_frac * np.abs(mdl.sampled.B_m).sum(axis=1) * du
    cs = constraint_set(mdl, lim, np.full(m, du), wx, np.zeros(m))
    return cs, np.ones(n_p + m), np.ones(m), mdl.equilibrium(0, 1.0)

def random_cascade(seed: int, n_p: int, m: int, unstable: bool, ts: float = 0.2, wx: float = 0.005):
    """A random plant (1) with n_p outputs |y| <= 1 (so C_0 is bounded), |u| <= 1, |Delta u| <= 0.2
    and W_x = {|w| <= wx}; ``unstable`` shifts the slowest eigenvalue to +0.1 .. +0.3."""
    from controller_node.core.constraints import Limits, constraint_set
    from controller_node.core.model import Plant

    rng = np.random.default_rng(seed)
    A = random_stable(rng, n_p, 0.3, 3.0)
    if unstable:
        A = A + (rng.uniform(0.1, 0.3) - np.max(np.linalg.eigvals(A).real)) * np.eye(n_p)
    B = rng.normal(size=(n_p, m))
    Cp = rng.normal(size=(n_p, n_p))
    mdl = Plant.from_matrices(A, B, Cp, np.zeros((n_p, m))).sampled(ts).incremental()
    lim = Limits.from_bounds(n_p, n_p, m, y_min=-np.ones(n_p), y_max=np.ones(n_p), u_min=-np.ones(m),
                             u_max=np.ones(m))
    return constraint_set(mdl, lim, np.full(m, 0.2), W_x=np.full(n_p, wx))

# --- real processes and sessions on loopback --------------------------------------------------

def zenoh_session(connect_port: int):
    """A peer session in the test process, connected to a node on 127.0.0.1, multicast off."""
    import zenoh

    from protocol.session import make_config

    return zenoh.open(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{connect_port}"]))


def ask(session, key, payload: bytes, timeout=5.0):
    """One query that must get exactly one reply: ("ok", payload bytes) or ("err", ErrorReply)."""
    from protocol.codec import decode
    from protocol.messages import ErrorReply

    replies = list(session.get(key, payload=payload, timeout=timeout))
    assert len(replies) == 1, f"expected exactly one reply on {key}, got {len(replies)}"
    r = replies[0]
    if r.ok is not None:
        return "ok", r.ok.payload.to_bytes()
    return "err", decode(r.err.payload.to_bytes(), ErrorReply)


def _actuator_factory():
    import pytest

    @pytest.fixture
    def actuator(procs):
        """Factory: start an actuator-node (vehicle case) with extra flags, owned by the test's
        ``procs`` (tests/processes.py): all stopped at teardown, frozen ones too."""
        from casestudy.processes import free_port

        def start(*extra, port=None, model=ACTUATOR):
            port = port or free_port()
            return procs.start_actuator(port, model, CASE, extra=list(extra)), port

        return start

    return actuator


actuator = _actuator_factory()


def wait_alive(session, key: str, timeout: float = 10.0) -> None:
    from protocol.session import wait_for_liveliness

    assert wait_for_liveliness(session, key, timeout), f"no liveliness token at {key}"


def genuine_state(key: str, state) -> bool:
    """Does the plant state carry the tag of the session key ``key`` (protocol.auth)?"""
    from protocol.auth import state_tag, tag_ok

    return tag_ok(state_tag(key, state.loop_id, state.seq, state.k, state.t, state.x_p, state.u_held), state.auth)


class ControllerSession:
    """A contract session opened by hand over Zenoh, as a test's stand-in controller: one
    error-set request for the vehicle case (du_max 0.3 degree unless given), accepted under
    ``controller_id``; then tagged loop requests and commands (protocol.auth).

    ``session`` is a Zenoh session in the test process, ``keys`` the actuator's Keys.
    """

    def __init__(self, session, keys, controller_id: str = "controller", du_max=None, case=CASE, ts=None):
        from controller_node.design.case import load_case
        from controller_node.node.remote import ZenohActuatorPort

        c = load_case(case)
        self.port = ZenohActuatorPort(session, keys, timeout=5.0, retries=1, controller_id=controller_id)
        du = np.atleast_1d(np.deg2rad(0.3) if du_max is None else np.asarray(du_max, float))
        self.port.error_sets(du, c.ts if ts is None else ts, c.plant.A, c.plant.B)
        self.reply = self.port.replies[(tuple(du.tolist()), float(c.ts if ts is None else ts))]
        self.ack = self.port.accept_reply(self.reply)
        self.key = self.port.session_key
        self.controller_id = controller_id

    def loop_start(self, loop_id: str, purpose: str = "reset"):
        from protocol.auth import request_tag
        from protocol.messages import LoopStart

        cid = None if self.controller_id == "controller" else self.controller_id
        return LoopStart(loop_id=loop_id, controller_id=cid, auth=request_tag(self.key, purpose, loop_id))

    def command(self, loop_id: str, seq: int, k: int, u):
        from protocol.auth import command_tag
        from protocol.messages import Command

        u = [float(v) for v in np.atleast_1d(u)]
        return Command(loop_id=loop_id, seq=seq, k=k, u=u, auth=command_tag(self.key, loop_id, seq, k, u))

    def genuine(self, state) -> bool:
        return genuine_state(self.key, state)
