"""Selection among several suppliers (``controller-node select``).

The controller discovers every actuator on the Zenoh network under ``<prefix>/actuator/*``
(their liveliness tokens ``<prefix>/actuator/<id>/alive``), keeps those that offer the kind of
input its case needs (:func:`match_declaration`), runs Algorithm 1 with each of them for the
same DeltaUbar, and ranks the contracts it got by what the OEM cares about (:func:`rank`):

1. **reachable setpoints**: for every referenced signal of the case, the range [min, max] of its
   value over the equilibria in C (the "max_equilibrium" of the report, both ends);
2. **volume of C** in the controller's state space (x_p, v): exact from C's vertices (qhull)
   up to 6 dimensions, a Monte-Carlo hit rate in C's bounding box above (fixed seed), and not
   computed for an implicit (lifted) C;
3. **response time**: the time the MPC of the contract needs, in a nominal closed loop on the
   controller's own plant model (w = 0; the actuator's model is never needed), to bring the
   first referenced signal from rest to 90 % of a step to a setpoint every candidate can reach.

Only the controller's knowledge is used: the plant model, the declarations and the declared
error sets. Everything a peer sends is checked; a peer that lies about its id, declares another
number of inputs, never answers, or dies during the negotiation is skipped with a reason, never
a crash. The schema of ``selection.json`` is in docs/selection.md; the metrics are in
:mod:`controller_node.design.metrics`, the command line in :mod:`controller_node.cli.select`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from protocol.codec import ProtocolError, content_hash
from protocol.config import ConfigError
from protocol.constants import PROTOCOL_VERSION
from protocol.keys import Keys, check_id, check_prefix
from protocol.messages import ActuatorDeclaration

from ..core.mpc.target import TargetCalculator, TargetError
from ..core.negotiation import NegotiationError, negotiate
from ..core.rci.result import RCIError
from ..design.build import model_for, negotiate_design, rci_for
from ..design.kinds import DesignKind
from ..design.metrics import c_volume, response_time
from .errors import ActuatorUnavailable, RemoteError
from .remote import ZenohActuatorPort, as_declaration, query

__all__ = ["discover", "match_declaration", "rank", "select", "Candidate", "SelectionResult", "DEFAULT_WEIGHTS",
           "SELECTION_SCHEMA"]

log = logging.getLogger("controller_node")

SELECTION_SCHEMA = "cascade-contract/selection/1"
#: weights of (reachable setpoints, volume of C, response time) in the score
DEFAULT_WEIGHTS = (0.5, 0.25, 0.25)
#: the response step is STEP_FRACTION of the smallest holdable maximum among the candidates
STEP_FRACTION = 0.8



# --- discovery ----------------------------------------------------------------------------------

def _ids_from_replies(replies, prefix: str) -> set[str]:
    head, out = f"{prefix}/actuator/", set()
    for r in replies:
        if r.ok is None:
            continue
        key = str(r.ok.key_expr)
        if key.startswith(head) and key.endswith("/alive"):
            aid = key[len(head):-len("/alive")]
            try:
                out.add(check_id(aid, "actuator id"))
            except ValueError:
                log.warning("ignored a liveliness token with a malformed actuator id: %r", key)
    return out


def discover(session, prefix: str = "cascade", wait: float = 10.0, settle: float = 1.0,
             expect: tuple[str, ...] = ()) -> list[str]:
    """The ids of the actuators whose liveliness tokens ``<prefix>/actuator/<id>/alive`` are on
    the network, sorted.

    Polls until every id of ``expect`` is seen, or, without ``expect``, until at least one is
    seen and the set has not changed for ``settle`` seconds; gives up after ``wait`` seconds
    (a ``get()`` right after the session opened can find nothing: the links are still coming up).
    """
    try:
        check_prefix(prefix)
        expect = tuple(check_id(e, "--expect") for e in expect)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    for name, v in (("wait", wait), ("settle", settle)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ConfigError(f"--{name}: must be a finite number >= 0, got {v!r}")

    key = Keys(prefix).any_actuator_liveliness        # <prefix>/actuator/*/alive
    t0 = time.monotonic()
    seen: set[str] = set()
    changed = t0
    while True:
        now = time.monotonic()
        left = t0 + wait - now
        got = _ids_from_replies(session.liveliness().get(key, timeout=max(0.05, min(1.0, left))), prefix)
        now = time.monotonic()
        if got - seen:
            seen |= got
            changed = now
        if expect and set(expect) <= seen:
            break
        if not expect and seen and now - changed >= settle:
            break
        if now - t0 >= wait:
            break
        time.sleep(0.1)
    return sorted(seen)


# --- compatibility ------------------------------------------------------------------------------

def match_declaration(case, key_id: str, decl, dc_gain=None) -> str | None:
    """None if the declaration ``decl`` (a decoded :class:`protocol.messages.ActuatorDeclaration`, received
    under the key of actuator ``key_id``) offers the kind of input ``case`` needs; else the reason
    to skip it, one line.

    The kind of input: the declaration speaks this protocol version, names the actuator of its key,
    has the case's number of inputs, its dc gain equals ``dc_gain`` when one is required (the
    declaration has no units: the gain is what says "volts in, flow out"), and U_p n U_a in
    command units contains the rest command 0 in its interior (the loop starts at rest).
    """
    if not isinstance(decl, ActuatorDeclaration):
        raise TypeError(f"decl must be a decoded ActuatorDeclaration, got {type(decl).__name__}")
    m = case.plant.m
    if decl.actuator_id != key_id:
        return (f"declares actuator_id {decl.actuator_id!r} under the key of {key_id!r} (a peer that is not "
                "who its key says)")
    if decl.protocol_version != PROTOCOL_VERSION:
        return f"speaks protocol version {decl.protocol_version}; this controller speaks {PROTOCOL_VERSION}"
    if decl.n_inputs != m:
        names = ", ".join(case.plant.input_names) or "?"
        return f"has {decl.n_inputs} input(s); the case's plant takes {m} ({names})"
    gain = None if decl.dc_gain is None else np.asarray(decl.dc_gain, float)
    if dc_gain is not None:
        want = np.broadcast_to(np.asarray(dc_gain, float), (m,))
        have = np.ones(m) if gain is None else gain
        if not np.allclose(have, want, rtol=1e-6, atol=0.0):
            return f"declares dc gain {have.tolist()}; this selection requires {want.tolist()} (--dc-gain)"
    lo, hi = case.input_range(gain)
    lo = np.maximum(lo, np.asarray(decl.u_min, float))
    hi = np.minimum(hi, np.asarray(decl.u_max, float))
    if np.any(lo >= 0) or np.any(hi <= 0):
        return (f"U_p n U_a = [{lo.tolist()}, {hi.tolist()}] (command units) does not contain the rest command 0 "
                "inside; its range does not fit this plant")
    return None


# --- candidates and ranking ---------------------------------------------------------------------

@dataclass(eq=False)
class Candidate:
    """One actuator found on the network, and what became of it."""

    actuator_id: str
    status: str = "pending"          # "ranked" or "skipped"
    reason: str = ""                 # why it was skipped
    notes: list = field(default_factory=list)
    declaration: dict | None = None
    contract: dict | None = None
    metrics: dict = field(default_factory=dict)
    score: float | None = None
    rank: int | None = None
    accepted: bool | None = None     # the chosen one: did it agree the contract
    # not in the JSON
    port: object = None
    model: object = None
    neg: object = None

    def skip(self, reason: str) -> "Candidate":
        self.status, self.reason = "skipped", reason
        log.warning("select: %s skipped: %s", self.actuator_id, reason)
        return self

    def doc(self) -> dict:
        return {"actuator_id": self.actuator_id, "status": self.status, "rank": self.rank, "score": self.score,
                "reason": self.reason or None, "notes": list(self.notes), "declaration": self.declaration,
                "contract": self.contract, "metrics": self.metrics, "accepted": self.accepted}


def check_weights(weights) -> tuple[float, float, float]:
    try:
        w = tuple(float(x) for x in weights)
    except (TypeError, ValueError):
        raise ConfigError(f"--weights: expected three numbers, got {weights!r}") from None
    if len(w) != 3 or not all(math.isfinite(x) and x >= 0 for x in w) or sum(w) <= 0:
        raise ConfigError(f"--weights: expected three finite numbers >= 0 (reachable setpoints, volume of C, "
                          f"response time), not all 0; got {list(weights)}")
    return w


def rank(cands: list[Candidate], weights=DEFAULT_WEIGHTS, setpoints: str = "reachable") -> list[str]:
    """Score and rank the negotiated candidates in place (``status == "ranked"``); returns notes.

    Each criterion is normalised to the best candidate, so that 1 is the best and scores compare:

    - reachable setpoints: the width max - min of each referenced signal's range over the
      equilibria in C (``setpoints="holdable"``: over those the loop holds robustly, x_e in
      C ~ W_x), divided by the largest width among the candidates, averaged over the signals;
    - volume of C: (volume / largest volume) ** (1 / dim), a length ratio like the first;
    - response time: shortest time / this time (0 if the step was never reached; missing if no
      candidate reached it).

    score = sum(w_i * criterion_i) / sum(w_i) over the criteria every candidate has (a criterion
    missing for one, e.g. the volume of an implicit C, is dropped for all, with a note). Ties of
    the score go to the criteria in the order above, then to the id.
    """
    w = check_weights(weights)
    if setpoints not in ("reachable", "holdable"):
        raise ConfigError(f"--setpoints: expected reachable or holdable, got {setpoints!r}")
    ranked = [c for c in cands if c.status == "ranked"]
    notes: list[str] = []
    if not ranked:
        return notes
    sp_key = f"{setpoints}_setpoints"
    names = list(ranked[0].metrics[sp_key])

    def width(c, nm):
        s = c.metrics[sp_key][nm]
        lo, hi = s["min"], s["max"]
        return 0.0 if lo is None or hi is None or not (hi > lo) else float(hi - lo)

    best_w = {nm: max(width(c, nm) for c in ranked) for nm in names}
    crit: dict[str, list[float | None]] = {"reachable": [], "volume": [], "response": []}
    vols = [c.metrics.get("volume") for c in ranked]
    times = [c.metrics.get("response_time") for c in ranked]
    dim = ranked[0].metrics.get("dimension", 1)
    vmax = max((x for x in vols if x is not None), default=None)
    tmin = min((x for x in times if x is not None), default=None)
    for c, v, t in zip(ranked, vols, times):
        crit["reachable"].append(float(np.mean([width(c, nm) / best_w[nm] if best_w[nm] > 0 else 0.0
                                                for nm in names])) if names else 0.0)
        crit["volume"].append(None if v is None or not vmax else float((v / vmax) ** (1.0 / dim)))
        # never reached: 0; reached by none (e.g. no common holdable step): the criterion is missing
        crit["response"].append(None if tmin is None else 0.0 if t is None else float(tmin / t))
    active = []
    for (name, vals), wi in zip(crit.items(), w):
        if wi == 0:
            continue
        if any(v is None for v in vals):
            notes.append(f"criterion '{name}' dropped for every candidate: missing for "
                         f"{', '.join(c.actuator_id for c, v in zip(ranked, vals) if v is None)}")
            continue
        active.append((name, wi))
    total = sum(wi for _, wi in active)
    for i, c in enumerate(ranked):
        c.metrics["criteria"] = {k: v[i] for k, v in crit.items()}
        c.score = None if total == 0 else float(sum(wi * crit[nm][i] for nm, wi in active) / total)
    if total == 0:
        notes.append("no criterion left to rank by; ranked by id")

    def key(c):
        cr = c.metrics["criteria"]
        return (-(c.score or 0.0), -(cr["reachable"] or 0.0), -(cr["volume"] or 0.0), -(cr["response"] or 0.0),
                c.actuator_id)

    for i, c in enumerate(sorted(ranked, key=key)):
        c.rank = i + 1
    return notes


# --- the selection ------------------------------------------------------------------------------

@dataclass(eq=False)
class SelectionResult:
    candidates: list[Candidate]
    chosen: Candidate | None
    step: float | None
    notes: list[str]
    du_bar: np.ndarray
    weights: tuple[float, float, float]
    missing: list[str]
    require: float | None = None
    setpoints: str = "reachable"

    def ordered(self) -> list[Candidate]:
        return sorted(self.candidates, key=lambda c: (c.rank is None, c.rank or 0, c.actuator_id))


def _declaration_doc(d) -> dict:
    return {"n_inputs": d.n_inputs, "u_min": list(d.u_min), "u_max": list(d.u_max),
            "dc_gain": None if d.dc_gain is None else list(d.dc_gain), "menu": d.menu is not None}


def _negotiate_one(session, case, prefix: str, aid: str, du_bar, timeout: float, retries: int,
                   controller_id: str, dc_gain, require=None) -> Candidate:
    """Declaration, match, Algorithm 1 and the set metrics for one actuator; never raises for
    anything the peer does."""
    c = Candidate(aid)
    keys = Keys(prefix, aid)
    try:
        d = query(session, keys.declaration, None, ActuatorDeclaration, timeout, retries)
    except ActuatorUnavailable:
        return c.skip(f"no declaration within {(retries + 1)} x {timeout:g} s (a token, but nobody answers)")
    except RemoteError as exc:
        return c.skip(f"unusable declaration: {exc}")
    c.declaration = _declaration_doc(d)
    # several processes under one id (e.g. started without --id): Zenoh consolidates their tokens
    # and replies into one, so ask every queryable and count; the contract could not be told apart
    n = sum(1 for r in session.get(keys.declaration, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE,
                                   target=zenoh.QueryTarget.ALL) if r.ok is not None)
    if n > 1:
        return c.skip(f"{n} processes answer under the id {aid!r} (several actuators started with the same --id?); "
                      "they cannot be told apart: give each its own --id")
    why = match_declaration(case, aid, d, dc_gain)
    if why:
        return c.skip(why)
    decl = as_declaration(d)
    port = ZenohActuatorPort(session, keys, timeout, retries=retries, controller_id=controller_id)
    t0 = time.perf_counter()
    try:
        if require is None:
            model, neg = negotiate_design(case, port, du_bar, DesignKind.ROBUST, decl, progress=False)
        else:   # the largest Delta U in DeltaUbar that keeps +-require reachable (bisection)
            model = model_for(case, decl)
            neg = negotiate(port, model, du_bar=du_bar, limits=case.limits(decl.dc_gain), declaration=decl,
                            rci=rci_for(case, False), strategy="bisection", equilibria=(require[0], -require[1],
                                                                                        require[1]))
    except ActuatorUnavailable as exc:
        return c.skip(f"stopped answering during the negotiation: {exc}")
    except RemoteError as exc:
        return c.skip(f"refused during the negotiation: {exc}")
    except (NegotiationError, RCIError) as exc:
        return c.skip(f"no contract: {exc}")
    except (ConfigError, ValueError, ProtocolError) as exc:
        return c.skip(f"its answers are unusable for this case: {type(exc).__name__}: {exc}")
    except Exception as exc:   # a peer must never crash the selection
        log.exception("select: negotiation with %s failed", aid)
        return c.skip(f"negotiation failed ({type(exc).__name__}: {exc})")
    seconds = time.perf_counter() - t0
    ct = neg.contract
    rep = port.reply_for(ct)

    c.contract = {"contract_id": content_hash(rep), "du_max": ct.du_max.tolist(), "ts": float(ct.ts),
                  "W_x": ct.W_x.tolist(), "W_u": ct.W_u.tolist(), "u_lo": ct.u_lo.tolist(), "u_hi": ct.u_hi.tolist()}
    if not np.any(ct.W_x > 0) and not np.any(ct.W_u > 0):
        c.notes.append("declares W_x = W_u = 0: an ideal actuator (the contract monitor will tell in a run)")
    if np.any(ct.du_max < np.asarray(du_bar, float) * (1 - 1e-12)):
        c.notes.append(f"Delta U below DeltaUbar after {len(neg.attempts)} rounds")
    try:
        ranges = TargetCalculator(model, neg.rci.C, case.references).reachable_ranges()
        held = TargetCalculator(model, neg.rci.C, case.references, hold=neg.constraints).reachable_ranges()
    except TargetError as exc:
        return c.skip(f"its C holds no equilibrium of the references: {exc}")
    vol, vmethod = c_volume(neg.rci.C)
    c.metrics = {
        "reachable_setpoints": {s.name: {"min": _num(lo), "max": _num(hi), "unit": case.unit(s.name)}
                                for s, (lo, hi) in zip(case.references, ranges)},
        "holdable_setpoints": {s.name: {"min": _num(lo), "max": _num(hi)} for s, (lo, hi) in zip(case.references, held)},
        "volume": vol, "volume_method": vmethod, "dimension": int(model.n),
        "rci_method": neg.rci.method, "rci_rows": int(neg.rci.C.n_rows),
        "certified": bool(neg.rci.certified), "negotiation_rounds": len(neg.attempts),
        "negotiation_seconds": seconds,
    }
    c.status, c.port, c.model, c.neg = "ranked", port, model, neg
    return c


def _num(x) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def select(session, case, prefix: str, ids: list[str], du_bar, *, timeout: float = 5.0, retries: int = 1,
           controller_id: str = "controller", weights=DEFAULT_WEIGHTS, step: float | None = None,
           dc_gain=None, accept: bool = True, missing: list[str] | None = None,
           require_setpoint: float | None = None, setpoints: str | None = None) -> SelectionResult:
    """Negotiate with every actuator of ``ids``, rank them and (``accept``) agree the contract of
    the best one that still answers; the others are told their contract is declined."""

    try:
        check_prefix(prefix)
        check_id(controller_id, "--controller-id")
        ids = [check_id(i, "actuator id") for i in ids]
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    w = check_weights(weights)
    if setpoints is None:     # what the case's loop tracks: equilibria in C, or the holdable ones
        setpoints = "holdable" if case.holdable_targets else "reachable"
    if setpoints not in ("reachable", "holdable"):
        raise ConfigError(f"--setpoints: expected reachable or holdable, got {setpoints!r}")
    m = case.plant.m
    du_bar = np.asarray(du_bar, float).reshape(-1)
    if du_bar.shape != (m,) or not np.all(np.isfinite(du_bar)) or np.any(du_bar <= 0):
        raise ConfigError(f"du_max: expected {m} finite value(s) > 0, got {du_bar.tolist()}")
    if step is not None and not (math.isfinite(step) and step != 0):
        raise ConfigError(f"--step: must be a finite nonzero number, got {step}")
    require = None
    if require_setpoint is not None:
        first = case.references[0]
        if not (math.isfinite(require_setpoint) and require_setpoint > 0):
            raise ConfigError(f"--require-setpoint: must be a finite number > 0, got {require_setpoint}")
        if first.kind != "state":
            raise ConfigError(f"--require-setpoint: the first reference {first.name!r} is an output; the "
                              "negotiation's equilibrium test takes a plant state")
        require = (first.index, float(require_setpoint))
    cands = [_negotiate_one(session, case, prefix, aid, du_bar, timeout, retries, controller_id, dc_gain, require)
             for aid in ids]
    notes: list[str] = []
    ok = [c for c in cands if c.status == "ranked"]
    # the response step: a setpoint every candidate can hold (the MPC keeps its successor in C for
    # every w in W, so it settles only at holdable equilibria), in the direction of the larger reach
    if ok and step is None:
        first = case.references[0].name
        his = [c.metrics["holdable_setpoints"][first]["max"] for c in ok]
        los = [c.metrics["holdable_setpoints"][first]["min"] for c in ok]
        up = min((h for h in his if h is not None), default=None)
        down = max((lo for lo in los if lo is not None), default=None)
        if up is not None and up > 0 and (down is None or up >= -down):
            step = STEP_FRACTION * up
        elif down is not None and down < 0:
            step = STEP_FRACTION * down
    for c in ok:
        if step is None:
            c.metrics["response_time"] = None
            continue
        try:
            c.metrics["response_time"] = response_time(case, c.model, c.neg, step)
        except Exception as exc:   # the controller's own computation; say so, rank without it
            c.metrics["response_time"] = None
            c.notes.append(f"response time not computed ({type(exc).__name__}: {exc})")
        c.metrics["response_step"] = step
    if ok and step is None:
        notes.append("no common reachable setpoint: response time not computed")
    notes += rank(cands, w, setpoints)
    chosen = None
    for c in sorted(ok, key=lambda c: c.rank):
        if not accept:
            chosen = c
            break
        try:
            ack = c.port.accept(c.neg.contract)
        except (ActuatorUnavailable, RemoteError) as exc:
            c.accepted = False
            c.notes.append(f"ranked {c.rank}, but did not agree the contract: {exc}")
            notes.append(f"{c.actuator_id} (rank {c.rank}) did not agree its contract; trying the next")
            continue
        c.accepted = bool(ack.accepted)
        if ack.accepted:
            chosen = c
            break
        c.notes.append(f"ranked {c.rank}, but refused the contract: {ack.message}")
    if accept:
        for c in ok:
            if c is chosen or c.accepted is False:
                continue
            try:   # tell the others (best effort, no retry: one may have gone meanwhile)
                c.port.retries = 0
                c.port.accept(c.neg.contract, accepted=False)
                c.notes.append("contract declined (not chosen)")
            except Exception as exc:
                c.notes.append(f"could not decline its contract ({type(exc).__name__})")
    return SelectionResult(cands, chosen, step, notes, du_bar, w, list(missing or []), require_setpoint, setpoints)
