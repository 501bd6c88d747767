"""What the actuator service keeps for its peers, each bounded by bytes, not by counts.

A peer can make the actuator remember things: computed gains and refusals, queued requests. Each
store here has a byte budget; an estimate of every entry's size is charged against it on
insertion and the oldest entries go first. (Replies are not kept at all: an acceptance carries
the reply's issuer tag, protocol.auth.issuer_tag.)

Requesters are told apart by the prefix of their request ids (``<prefix>-<n>``, as
:class:`controller_node.node.remote.ZenohActuatorPort` sends them). That identity is not
authenticated (Zenoh 1.x gives a queryable no verified identity of the querier): it makes the
service fair to honest clients, while a peer that invents a new id per request only shares the
total bound, and is answered ``BUSY`` once that is full.
"""

from __future__ import annotations

import threading
from collections import OrderedDict, deque
from typing import Any, Hashable

__all__ = ["client_of", "ByteLRU", "FairQueue", "FLOAT_BYTES", "list_bytes"]

#: Bytes charged per float held in a Python list (the float object and the list slot).
FLOAT_BYTES = 32
ENTRY_OVERHEAD = 1200   # measured with tracemalloc: a cached gains entry of the vehicle case takes ~1,160 B


def list_bytes(*lists) -> int:
    """Estimated bytes of the given (nested) lists of floats."""
    n = 0
    for x in lists:
        if x is None:
            continue
        if x and isinstance(x[0], list):
            n += sum(len(r) for r in x) * FLOAT_BYTES + 64 * len(x)
        else:
            n += len(x) * FLOAT_BYTES
    return n + ENTRY_OVERHEAD


def client_of(request_id: str | None) -> str:
    """The requester a request id belongs to: the text before its last ``-`` (or the whole id)."""
    if not request_id:
        return ""
    head, sep, _ = request_id.rpartition("-")
    return head if sep and head else request_id


class ByteLRU:
    """A mapping with a byte budget: ``put(key, value, size)``, oldest out first. Thread-safe."""

    def __init__(self, budget: int):
        self.budget, self.used = budget, 0
        self._d: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            hit = self._d.get(key)
            if hit is None:
                return None
            self._d.move_to_end(key)
            return hit[0]

    def put(self, key, value, size: int) -> None:
        if size > self.budget:
            return                                   # never kept: would evict everything else
        with self._lock:
            old = self._d.pop(key, None)
            if old is not None:
                self.used -= old[1]
            self._d[key] = (value, size)
            self.used += size
            while self.used > self.budget:
                _, (_, s) = self._d.popitem(last=False)
                self.used -= s

    def __len__(self) -> int:
        return len(self._d)


class FairQueue:
    """Queued work per requester, served round robin, bounded per requester and in total.

    ``offer(client, item, size)`` returns False at once when the requester already has
    ``per_client`` items waiting, or the queue holds ``max_items`` items or ``max_bytes`` bytes:
    the caller answers BUSY. ``take()`` blocks for the next item (None once closed).
    """

    def __init__(self, per_client: int, max_items: int, max_bytes: int):
        self.per_client, self.max_items, self.max_bytes = per_client, max_items, max_bytes
        self._q: OrderedDict[str, deque] = OrderedDict()
        self.items = self.bytes = 0
        self._cv = threading.Condition()
        self._closed = False

    def offer(self, client: str, item, size: int) -> bool:
        with self._cv:
            if self._closed:
                return False
            q = self._q.get(client)
            if (q is not None and len(q) >= self.per_client) or self.items >= self.max_items \
                    or self.bytes + size > self.max_bytes:
                return False
            if q is None:
                q = self._q[client] = deque()
            q.append((item, size))
            self.items += 1
            self.bytes += size
            self._cv.notify()
            return True

    def take(self, timeout: float | None = None):
        with self._cv:
            while not self._q and not self._closed:
                if not self._cv.wait(timeout):
                    return None
            if self._closed:
                return None
            client, q = next(iter(self._q.items()))
            item, size = q.popleft()
            del self._q[client]
            if q:
                self._q[client] = q          # to the back of the round
            self.items -= 1
            self.bytes -= size
            return item

    def drain(self) -> list:
        """Close the queue and return what was still waiting (for the caller to finalise)."""
        with self._cv:
            self._closed = True
            left = [it for q in self._q.values() for it, _ in q]
            self._q.clear()
            self.items = self.bytes = 0
            self._cv.notify_all()
            return left
