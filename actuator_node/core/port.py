"""The actuator's side of Algorithm 1 in the same process: what a notebook or ``make reproduce``
uses in place of the Zenoh service. It answers with the same information the service discloses
(U_a, the dc gain if declared, and W_x, W_u per request), never the model.

It returns plain records with the attributes the controller's ``ActuatorPort`` reads
(``u_min``, ``u_max``, ``dc_gain``; ``W_x``, ``W_u``, ``W_x_paper``), so that this package does
not import ``controller_node`` (the privacy boundary runs between the two packages).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .disclosure import Disclosure
from .error_sets import ErrorSets, error_sets  # noqa: F401 (ErrorSets: the return type, in docs)
from .errors import RequestError
from .intersample import intersample_bounds, intersample_gains
from .model import ActuatorModel
from .switching import SwitchBounds, switch_bounds

__all__ = ["LocalActuatorPort", "DeclaredRange", "IntersampleErrorSets"]


@dataclass(frozen=True)
class DeclaredRange:
    """Step 1 of Algorithm 1: U_a = [u_min, u_max] and the declared dc gain (None: unit gain)."""

    u_min: np.ndarray
    u_max: np.ndarray
    dc_gain: np.ndarray | None = None
    menu: tuple | None = None


@dataclass(frozen=True)
class DeclaredErrorSets:
    """W_x, W_u as declared under disclosure control (rounded up; no W_x_paper)."""

    W_x: np.ndarray
    W_u: np.ndarray
    W_x_paper: None = None


@dataclass(frozen=True)
class IntersampleErrorSets:
    """W_x, W_u at the sampling instants and W_x^inter, W_u^inter for every t between them
    (:mod:`actuator_node.core.intersample`); rounded up under disclosure control."""

    W_x: np.ndarray
    W_u: np.ndarray
    W_x_inter: np.ndarray
    W_u_inter: np.ndarray
    W_x_paper: np.ndarray | None = None


class LocalActuatorPort:
    """An in-process actuator port around a private :class:`ActuatorModel`, optionally with the
    service's disclosure control (:class:`~actuator_node.core.disclosure.Disclosure`: outward rounding,
    a menu), so that its cost can be measured without Zenoh."""

    def __init__(self, model: ActuatorModel, disclosure: Disclosure | None = None):
        if not isinstance(model, ActuatorModel):
            raise TypeError("LocalActuatorPort needs an ActuatorModel (actuator_node.load_actuator or "
                            "ActuatorModel.from_matrices)")
        self._model = model
        self._disclosure = disclosure or Disclosure()
        self._range = self._disclosure.declared_range(model.u_min, model.u_max)
        self.requests = 0

    def declare(self) -> DeclaredRange:
        m, d = self._model, self._disclosure
        menu = None if d.menu is None else tuple((ts, np.array(du)) for ts, du in d.menu)
        return DeclaredRange(np.array(self._range[0]), np.array(self._range[1]),
                             None if m.dc_gain is None else m.dc_gain.copy(), menu)

    def error_sets(self, du_max, ts, A_p, B_p, intersample: int | None = None):
        """(16a)-(16b) for Delta U = {|du| <= du_max}, T_s and the plant's input channel (A_p, B_p);
        with ``intersample = N`` also the bounds for every t between sampling instants, one row per
        cell of N equal cells of [0, T_s] (:class:`IntersampleErrorSets`)."""
        self.requests += 1
        d = self._disclosure
        if not d.match(float(ts), [float(v) for v in np.ravel(du_max)]):
            raise RequestError(f"(ts, du_max) = ({float(ts):g}, {np.ravel(du_max).tolist()}) is not on this "
                              "actuator's menu")
        e = error_sets(self._model, A_p, B_p, ts, du_max)
        if intersample:
            wx, wu = intersample_bounds(intersample_gains(self._model, A_p, B_p, ts, intersample), e.du_max)
            if d.round_digits is None:
                return IntersampleErrorSets(e.W_x, e.W_u, wx, wu, e.W_x_paper)
            return IntersampleErrorSets(np.array(d.bounds(e.W_x.tolist())), np.array(d.bounds(e.W_u.tolist())),
                                        np.array(d.rows(wx.tolist())), np.array(d.rows(wu.tolist())))
        if d.round_digits is None:
            return e
        return DeclaredErrorSets(np.array(d.bounds(e.W_x.tolist())), np.array(d.bounds(e.W_u.tolist())))

    def switch_bounds(self, du_from, du_to, ts, A_p, B_p, steps: int):
        """Transition bounds W_x^(s), W_u^(s), s = 0 .. steps, after a switch from Delta U = du_from
        to du_to (:func:`actuator_node.core.switching.switch_bounds`), rounded up under disclosure
        control like the error sets; the record has ``W_x``, ``W_u`` (one row per s), ``W_x_to``,
        ``W_u_to``."""
        self.requests += 1
        d = self._disclosure
        for name, du in (("du_from", du_from), ("du_to", du_to)):
            if not d.match(float(ts), [float(v) for v in np.ravel(du)]):
                raise RequestError(f"{name}: (ts, du) = ({float(ts):g}, {np.ravel(du).tolist()}) is not on this "
                                  "actuator's menu")
        sb = switch_bounds(self._model, A_p, B_p, ts, du_from, du_to, steps)
        if d.round_digits is None:
            return sb
        return SwitchBounds(sb.du_from, sb.du_to, np.array(d.rows(sb.W_x.tolist())), np.array(d.rows(sb.W_u.tolist())),
                            np.array(d.bounds(sb.W_x_to.tolist())), np.array(d.bounds(sb.W_u_to.tolist())))

