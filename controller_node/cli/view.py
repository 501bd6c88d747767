"""The live view (issue 10): a page on 127.0.0.1 that shows a ``controller-node run`` as it runs.

    controller-node run --plant CASE.toml ... --view 127.0.0.1:8765 [--view-hold 30]

prints ``live view: http://127.0.0.1:PORT/`` and serves, from a daemon thread (standard library
only, bound to the loopback address and nowhere else):

* ``/``           one self-contained HTML page (``view_page.html``: inline JS and SVG, no external
                  script), which polls
* ``/api/state``  the same data as strict JSON (no NaN or infinity: they are ``null``).

What it shows is the OEM's view from the controller's side, and only that: the case's signal
names, units and limits; every negotiation round as it happens (Delta U asked, W_x and W_u
answered, C empty or not, and the reachable setpoints of an accepted contract); for each design
a section of C_Delta_u at the equilibria (as ``fig5_rai_section.png``) with the measured state
moving in its coordinates (the first referenced signal, Delta u_1); the outputs as the controller
models them (y = C_p x_p + D_p v, :meth:`controller_node.core.loop.Trace.with_controller_view`) against their
limits; the bench's verdicts (aggregates, ``BenchReport``) and the run's events. The data come
from the two ports the controller already uses (:class:`ViewedActuatorPort`,
:class:`ViewedPlantPort`), so nothing of the actuator's private state can reach the page.

Memory is bounded: the last :data:`MAX_POINTS` points per loop (only the current loop's are sent), :data:`MAX_LOOPS` loops,
:data:`MAX_ROUNDS` rounds and :data:`MAX_EVENTS` events.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources

import numpy as np

from protocol.config import ConfigError

from ..core.loop import as_observation
from ..core.mpc.target import TargetCalculator
from ..core.negotiation import Outcome
from ..design.kinds import DesignKind
from ..design.records import c_section, jsonable

__all__ = ["ViewStore", "ViewedActuatorPort", "ViewedPlantPort", "start_view", "parse_address", "strict"]

log = logging.getLogger("controller_node.cli.view")

MAX_POINTS = 600
MAX_LOOPS = 16
MAX_ROUNDS = 200
MAX_EVENTS = 300
#: the only host the view binds to
LOOPBACK = "127.0.0.1"


def strict(x):
    """x as plain JSON values: arrays to lists, NaN and infinity to None (as ``summary.json``)."""
    return jsonable(x)


def _f(v) -> list:
    return [float(a) for a in np.asarray(v, float).ravel()]


class ViewStore:
    """Thread-safe state of the live view; the controller writes, the HTTP threads read."""

    def __init__(self, case, max_points: int = MAX_POINTS):
        self._lock = threading.Lock()
        self.max_points = int(max_points)
        P = case.plant
        units = lambda u, k: list(u) if u else [""] * k   # noqa: E731
        self._case = {
            "name": case.name, "ts": float(case.ts), "contracts_unit": case.contracts_unit,
            "states": {"names": list(P.state_names), "units": units(P.state_units, P.n)},
            "inputs": {"names": list(P.input_names), "units": units(P.input_units, P.m),
                       "lo": _f(case.u_lo), "hi": _f(case.u_hi)},
            "outputs": {"names": list(P.output_names), "units": units(P.output_units, P.p),
                        "lo": _f(case.y_lo), "hi": _f(case.y_hi)},
            "references": [{"name": s.name, "unit": case.unit(s.name), "kind": s.kind} for s in case.references],
        }
        self._t0 = time.time()
        self._status = "starting"
        self._rounds: deque = deque(maxlen=MAX_ROUNDS)
        self._negotiation = 0
        self._loops: deque = deque(maxlen=MAX_LOOPS)
        self._pending: dict = {}           # loop_id -> design info registered before its reset
        self._events: deque = deque(maxlen=MAX_EVENTS)
        self._run_events: list | None = None
        self._contract: dict | None = None
        self._C_y = self._D_y = None       # output map of the current model (command units)
        self._ref_row = None

    # --- writers (the controller's thread) ---------------------------------------------------
    def status(self, text: str) -> None:
        with self._lock:
            self._status = str(text)

    def attach_events(self, events: list) -> None:
        """The run's own events list (breaches, lost nodes, switches, unreachable requests)."""
        with self._lock:
            self._run_events = events

    def event(self, text: str) -> None:
        with self._lock:
            self._events.append({"t": round(time.time() - self._t0, 3), "text": str(text)})

    def round_asked(self, du) -> None:
        with self._lock:
            self._rounds.append({"negotiation": self._negotiation, "round": self._round_no() + 1,
                                 "du_max": _f(du), "W_x": None, "W_u": None, "state": "asked",
                                 "outcome": None, "accepted": None, "facets": None, "reachable": None,
                                 "t": round(time.time() - self._t0, 3)})

    def round_answered(self, W_x, W_u) -> None:
        with self._lock:
            r = self._open_round()
            if r is not None:
                r.update({"W_x": _f(W_x), "W_u": _f(W_u), "state": "answered"})

    def round_done(self, attempt) -> None:
        """A finished round (:class:`controller_node.core.negotiation.Attempt`)."""
        with self._lock:
            r = self._open_round()
            if r is None:
                self._rounds.append({"negotiation": self._negotiation, "round": self._round_no() + 1,
                                     "t": round(time.time() - self._t0, 3)})
                r = self._rounds[-1]
            C_empty = attempt.outcome in (Outcome.EMPTY, Outcome.NO_CERTIFICATE)
            r.update({"du_max": _f(attempt.du_max), "W_x": _f(attempt.W_x), "W_u": _f(attempt.W_u),
                      "state": "done", "accepted": bool(attempt.accepted), "outcome": str(attempt.reason),
                      "C_empty": C_empty if attempt.rci_facets or C_empty else None,
                      "facets": int(attempt.rci_facets) or None, "reachable": None})
            if attempt.accepted:          # this negotiation ends here; the next one is a new group
                self._negotiation += 1

    def begin_design(self, loop_id: str, design: DesignKind, d, case) -> None:
        """A design about to run its loop ``loop_id`` (``d``: :class:`controller_node.design.build.Design`)."""
        self._register(loop_id, design, d.negotiation, d.model, d.target, case, robust=DesignKind(design).robust)

    def begin_switching(self, name: str, sd, case) -> None:
        """The switching design's loops (:func:`controller_node.design.switching.run_switching`): the two
        fixed contracts, then the switching loop (drawn with C_F, the accepted envelope, and C_D
        dashed, the far-reaching contract's set after the dwell)."""
        tgt = sd.fast.target
        self._register(f"{name}-fixed-fast", "fixed fast (switching)", sd.fast.negotiation, sd.fast.model, tgt, case)
        self._register(f"{name}-fixed-slow", "fixed slow (switching)", sd.slow_declared, sd.fast.model, tgt, case)
        self._register(f"{name}-switching", "switching", sd.fast.negotiation, sd.fast.model, tgt, case,
                       second=sd.slow.negotiation)

    def switched(self, name: str, sw: dict) -> None:
        self.event(f"{name}-switching: t={sw['t']:g} s: switch {sw['from']} -> {sw['to']}")

    def _section(self, neg, model, e):
        if neg.rci.C.is_lifted:
            return None, "C is implicit (a lifted set): it has no explicit section to draw"
        if e is None:
            return None, "no equilibrium direction of the first reference: no section"
        try:
            V = c_section(neg, model, e)
        except Exception as exc:   # the view never stops the run
            return None, f"section not computed ({type(exc).__name__})"
        return (V.tolist(), "") if len(V) else (None, "the section is empty or unbounded")

    def _register(self, loop_id, design: str, neg, model, target, case, second=None, robust: bool = True) -> None:
        c = neg.contract
        method = neg.rci.method
        e = target.unit_direction()
        section, note = self._section(neg, model, e)
        section2 = None
        if second is not None:
            section2, _ = self._section(second, model, e)
            note = (note + "; " if note else "") + "dashed: C_D, the far-reaching contract's set (after the dwell)"
        try:
            ranges = TargetCalculator(model, neg.rci.C, case.references).reachable_ranges()
            reach = {s.name: {"min": lo, "max": hi, "unit": case.unit(s.name)}
                     for s, (lo, hi) in zip(case.references, ranges)}
        except Exception:
            reach = {}
        sp = model.sampled.plant
        info = {"loop_id": loop_id, "design": design, "du_max": _f(c.du_max),
                "W_x": _f(c.W_x if robust else np.zeros_like(c.W_x)),
                "W_u": _f(c.W_u if robust else np.zeros_like(c.W_u)),
                "W_x_declared": _f(c.W_x), "W_u_declared": _f(c.W_u),
                "U": {"lo": _f(c.u_lo), "hi": _f(c.u_hi)}, "rci_method": method,
                "rci_facets": int(neg.rci.C.n_rows), "reachable": reach, "section": section,
                "section2": section2, "section_note": note, "C_y": np.asarray(sp.C, float),
                "D_y": np.asarray(sp.D, float), "ref_row": np.asarray(target.Cs[0], float)}
        with self._lock:
            self._pending[loop_id] = info
            # the accepted rounds without setpoints yet get those of their contract
            for r in self._rounds:
                if r.get("accepted") and r.get("reachable") is None and r.get("du_max") == info["du_max"]:
                    r["reachable"] = reach

    def begin_loop(self, loop_id: str, n: int, m: int) -> None:
        info = None
        with self._lock:
            info = self._pending.pop(loop_id, None)
            loop = {"loop_id": loop_id, "design": None, "section": None,
                    "section_note": "no section for this loop (a loop of the switching design)",
                    "points": deque(maxlen=self.max_points), "k": None, "verdict": None, "done": False,
                    "t_start": round(time.time() - self._t0, 3)}
            if info is not None:
                loop.update({k: v for k, v in info.items() if k not in ("C_y", "D_y", "ref_row")})
                self._contract = {k: v for k, v in info.items()
                                  if k not in ("C_y", "D_y", "ref_row", "section", "section2")}
                self._C_y, self._D_y, self._ref_row = info["C_y"], info["D_y"], info["ref_row"]
            else:
                self._ref_row = None
            for lp in self._loops:
                lp["done"] = True
            self._loops.append(loop)
            self._status = f"running {loop_id}"

    def point(self, k: int, t: float, x_p, v, du) -> None:
        """One sampling instant: measured x_p(k), the held command v(k), the step Delta u(k)."""
        x_p, v, du = (np.asarray(a, float).ravel() for a in (x_p, v, du))
        with self._lock:
            if not self._loops:
                return
            lp = self._loops[-1]
            y = None
            if self._C_y is not None and self._C_y.shape[1] == x_p.size and self._D_y.shape[1] == v.size:
                y = self._C_y @ x_p + self._D_y @ v
            s = None
            if self._ref_row is not None and self._ref_row.size == x_p.size + v.size:
                s = float(self._ref_row @ np.concatenate([x_p, v]))
            lp["points"].append({"k": int(k), "t": float(t), "x_p": _f(x_p), "v": _f(v), "du": _f(du),
                                 "y": None if y is None else _f(y),
                                 "sec": None if s is None or du.size == 0 else [s, float(du[0])]})
            lp["k"] = int(k)

    def verdict(self, loop_id: str, rep) -> None:
        """The bench's aggregate verdict on a loop (``protocol.BenchReport``)."""
        with self._lock:
            for lp in self._loops:
                if lp["loop_id"] == loop_id:
                    lp["verdict"] = {"violations": int(rep.violations),
                                     "max_constraint_ratio": float(rep.max_constraint_ratio),
                                     "contract_breaches": rep.contract_breaches}
                    lp["done"] = True
                    if rep.violations:
                        self._events.append({"t": round(time.time() - self._t0, 3), "text": (
                            f"{loop_id}: the bench counted {int(rep.violations)} constraint violation(s) of the true "
                            f"cascade (max |value|/limit {float(rep.max_constraint_ratio):.4g})")})

    # --- reader ------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        with self._lock:
            events = [{"t": None, "text": str(e)} for e in list(self._run_events or [])[-MAX_EVENTS:]]
            doc = {"case": self._case, "status": self._status, "elapsed": round(time.time() - self._t0, 3),
                   "rounds": [dict(r) for r in self._rounds], "contract": self._contract,
                   # the points of the current (last) loop only: a poll stays small
                   "loops": [{**lp, "samples": len(lp["points"]),
                              "points": list(lp["points"]) if i == len(self._loops) - 1 else []}
                             for i, lp in enumerate(self._loops)],
                   "events": events + list(self._events)}
        return strict(doc)

    def json(self) -> bytes:
        return json.dumps(self.snapshot(), allow_nan=False, separators=(",", ":")).encode()

    # --- helpers (lock held) -------------------------------------------------------------------
    def _round_no(self) -> int:
        n = [r["round"] for r in self._rounds if r["negotiation"] == self._negotiation]
        return max(n) if n else 0

    def _open_round(self):
        if self._rounds and self._rounds[-1]["negotiation"] == self._negotiation and \
                self._rounds[-1].get("state") in ("asked", "answered"):
            return self._rounds[-1]
        return None


class _Guard:
    """Calls into the view never break the controller: a failure is logged once."""

    def __init__(self):
        self.warned = False

    def __call__(self, fn, *a):
        try:
            fn(*a)
        except Exception as exc:   # noqa: BLE001
            if not self.warned:
                self.warned = True
                log.warning("live view: %s: %s (the run goes on)", type(exc).__name__, exc)


class ViewedActuatorPort:
    """The actuator port, with every error-set request and answer and every negotiation round
    (:meth:`on_round`, passed to :func:`controller_node.core.negotiation.negotiate`) copied to the view."""

    def __init__(self, port, store: ViewStore):
        self._port, self._store, self._guard = port, store, _Guard()

    def __getattr__(self, name):
        return getattr(self._port, name)

    def error_sets(self, du_max, *a, **kw):
        self._guard(self._store.round_asked, du_max)
        ans = self._port.error_sets(du_max, *a, **kw)
        self._guard(self._store.round_answered, ans.W_x, ans.W_u)
        return ans

    def on_round(self, attempt) -> None:
        self._guard(self._store.round_done, attempt)


class ViewedPlantPort:
    """The bench (a :class:`controller_node.core.loop.LockstepPlant`), with each measured x_p(k), the held
    command v(k) and the step Delta u(k) copied to the view; both ways a loop can run on it: step
    by step (``apply``) or in the bench's receive callback (``run_lockstep``)."""

    def __init__(self, bench, store: ViewStore, m: int):
        self._bench, self._store, self._m, self._guard = bench, store, m, _Guard()
        self._obs = None
        self._v = np.zeros(m)

    def __getattr__(self, name):
        if name == "run_lockstep":
            run = getattr(self._bench, "run_lockstep")   # AttributeError if the bench has none

            def run_lockstep(loop_id, first, handler, *a, **kw):
                def seen(obs):
                    u = handler(obs)
                    self._record(as_observation(obs), u)
                    return u

                return run(loop_id, first, seen, *a, **kw)

            return run_lockstep
        return getattr(self._bench, name)

    def _record(self, obs, u) -> None:
        v = self._v if obs.u_held is None else np.asarray(obs.u_held, float).ravel()
        if u is not None:
            u = np.asarray(u, float).ravel()
            self._guard(self._store.point, obs.k, obs.k * self._store._case["ts"], obs.x_p, v, u - v)
            self._v = u
        else:
            self._v = v

    def reset(self, loop_id: str):
        st = self._bench.reset(loop_id)
        obs = as_observation(st)
        self._obs = obs
        self._v = np.zeros(self._m)
        self._guard(self._store.begin_loop, loop_id, obs.x_p.size, self._m)
        return st

    def report(self, loop_id: str):
        rep = self._bench.report(loop_id)
        self._guard(self._store.verdict, loop_id, rep)
        return rep

    def apply(self, loop_id: str, k: int, u):
        if self._obs is not None and self._obs.k == k:
            self._record(self._obs, u)
        st = self._bench.apply(loop_id, k, u)
        self._obs = as_observation(st)
        return st


def parse_address(text: str) -> tuple[str, int]:
    """``127.0.0.1:PORT`` (PORT 0: any free port). Any other host is refused: the view shows the
    OEM's data and is served on the loopback interface only."""
    host, sep, port = str(text).rpartition(":")
    if not sep:
        host, port = text, "0"
    if host == "localhost":
        host = LOOPBACK
    if host != LOOPBACK:
        raise ConfigError(f"--view: the live view binds to {LOOPBACK} only, got host {host!r} "
                          f"(use --view {LOOPBACK}:PORT; put a reverse proxy in front to show it elsewhere)")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(f"--view: port must be a number, got {port!r}") from None
    if not 0 <= p <= 65535:
        raise ConfigError(f"--view: port must be in 0 .. 65535, got {p}")
    return host, p


def page() -> bytes:
    return resources.files(__package__).joinpath("view_page.html").read_bytes()


class _Handler(BaseHTTPRequestHandler):
    store: ViewStore = None
    page: bytes = b""

    def do_GET(self):   # noqa: N802
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            self._send(200, "text/html; charset=utf-8", self.page)
        elif path == "/api/state":
            self._send(200, "application/json", self.store.json())
        else:
            self._send(404, "text/plain; charset=utf-8", b"not found\n")

    def _send(self, code: int, ctype: str, body: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Content-Security-Policy", "default-src 'none'; script-src 'unsafe-inline'; "
                         "style-src 'unsafe-inline'; connect-src 'self'; img-src 'self' data:")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *a):   # quiet: the controller's stdout is its table
        pass


class View:
    """The running server: ``url``, ``close(hold)``."""

    def __init__(self, store: ViewStore, address: str):
        host, port = parse_address(address)
        handler = type("Handler", (_Handler,), {"store": store, "page": page()})
        try:
            self.server = ThreadingHTTPServer((host, port), handler)
        except OSError as exc:
            raise ConfigError(f"--view: cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self.server.daemon_threads = True
        self.store = store
        self.url = f"http://{host}:{self.server.server_address[1]}/"
        self._thread = threading.Thread(target=self.server.serve_forever, name="live-view", daemon=True)
        self._thread.start()

    def close(self, hold: float = 0.0) -> None:
        if hold > 0:
            time.sleep(hold)
        self.server.shutdown()
        self.server.server_close()


def start_view(store: ViewStore, address: str) -> View:
    return View(store, address)
