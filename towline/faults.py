"""Network faults for the links we own: drop, delay and jitter, per stream (issue 7).

Pure logic, no sockets and no wall clock: the caller offers each datagram with the time it
really arrived and asks, at any later time, which datagrams are due; a delayed datagram
comes back with the time it *would* have arrived (its release time), so latency figures
and the receivers' clocks see the fault as the network would have produced it.

Fault model, one :class:`FaultInjector` per stream (per receiver, per link), seeded:

* each datagram is dropped with probability ``drop`` (independently: Bernoulli);
* a kept one is delayed by ``delay_ms`` plus a uniform ``[0, jitter_ms]`` draw, so with
  jitter larger than the gap between datagrams they are released out of order (what a
  receiver must count as *late*, not as an attack).

The spec is the text a user types after ``--fault``: ``drop=0.05,delay_ms=20,jitter_ms=5``
(``drop`` also takes a percentage, ``drop=5%``), optionally prefixed by the stream it
applies to (``payload:`` the default, or ``vehicle:``) and with an optional ``seed=N``.
A bad spec raises :class:`towline.scenario.ScenarioError` with source ``--fault``, the
offending key and what is allowed, which the CLI prints as one line (exit code 2).
"""

from __future__ import annotations

import heapq
import math
import random
from collections.abc import Iterable
from dataclasses import dataclass

from towline.scenario import ScenarioError

FAULT_STREAMS = ("payload", "vehicle")  # the payload-IMU broadcast (agents); the agent<->vehicle link (server)
FAULT_KEYS = ("drop", "delay_ms", "jitter_ms", "seed")
_ALLOWED = {
    "drop": "a probability 0..1 (or a percentage 0..100%)",
    "delay_ms": "a number of milliseconds >= 0 (at most 10000)",
    "jitter_ms": "a number of milliseconds >= 0 (at most 10000)",
    "seed": "an integer >= 0",
}
_MAX_MS = 10_000.0  # a 10 s "delay" is an outage, not a network fault: say so instead of queueing forever
_SOURCE = "--fault"


@dataclass(frozen=True)
class FaultSpec:
    """What to do to one stream's datagrams.

    stream     "payload" | "vehicle" (which link this spec is for)
    drop       probability [0, 1] that a datagram is lost
    delay_ms   fixed extra latency [ms]
    jitter_ms  extra latency drawn uniformly from [0, jitter_ms] per datagram [ms]
    seed       RNG seed (None: the caller derives one, e.g. from the scenario seed and the UAV)
    """

    stream: str = "payload"
    drop: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    seed: int | None = None

    @property
    def active(self) -> bool:
        return self.drop > 0.0 or self.delay_ms > 0.0 or self.jitter_ms > 0.0

    def text(self) -> str:
        """The spec back as ``--fault`` text (round-trips through :func:`parse_fault_spec`)."""
        parts = [f"drop={self.drop:g}", f"delay_ms={self.delay_ms:g}", f"jitter_ms={self.jitter_ms:g}"]
        if self.seed is not None:
            parts.append(f"seed={self.seed}")
        return f"{self.stream}:" + ",".join(parts)


def _bad(key: str, value: str, why: str = "") -> ScenarioError:
    got = f"got {value!r}" + (f" ({why})" if why else "")
    return ScenarioError(_SOURCE, key, f"{got}; allowed: {_ALLOWED[key]}")


def _number(key: str, value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise _bad(key, value, "not a number") from None
    if not math.isfinite(x):
        raise _bad(key, value, "not finite")
    return x


def parse_fault_spec(text: str) -> FaultSpec:
    """``[STREAM:]key=value,...`` -> :class:`FaultSpec` (keys ``drop``, ``delay_ms``, ``jitter_ms``, ``seed``).

    Raises ScenarioError("--fault", key, "got ...; allowed: ...") naming the first bad part.
    """
    body = text.strip()
    stream = "payload"
    head, sep, rest = body.partition(":")
    if sep and "=" not in head:
        stream = head.strip()
        body = rest
        if stream not in FAULT_STREAMS:
            raise ScenarioError(_SOURCE, "stream", f"got {stream!r}; allowed: {', '.join(FAULT_STREAMS)}")
    if not body.strip():
        keys = ", ".join(FAULT_KEYS)
        raise ScenarioError(_SOURCE, "spec", f"empty; expected KEY=VALUE[,KEY=VALUE...] with keys {keys}")
    vals: dict[str, object] = {}
    for part in body.split(","):
        key, eq, value = (s.strip() for s in part.partition("="))
        if not eq or not key:
            raise ScenarioError(_SOURCE, part.strip() or "spec",
                                f"expected KEY=VALUE with KEY one of {', '.join(FAULT_KEYS)}")  # fmt: skip
        if key not in FAULT_KEYS:
            raise ScenarioError(_SOURCE, key, f"unknown key; allowed keys: {', '.join(FAULT_KEYS)}")
        if key in vals:
            raise ScenarioError(_SOURCE, key, "given twice")
        if key == "drop":
            pct = value.endswith("%")
            p = _number(key, value[:-1] if pct else value) / (100.0 if pct else 1.0)
            if not 0.0 <= p <= 1.0:
                raise _bad(key, value, "out of range")
            vals[key] = p
        elif key == "seed":
            try:
                s = int(value)
            except ValueError:
                raise _bad(key, value, "not an integer") from None
            if s < 0:
                raise _bad(key, value, "negative")
            vals[key] = s
        else:
            ms = _number(key, value)
            if not 0.0 <= ms <= _MAX_MS:
                raise _bad(key, value, "out of range")
            vals[key] = ms
    return FaultSpec(stream=stream, **vals)  # type: ignore[arg-type]


def parse_fault_specs(texts: Iterable[str]) -> dict[str, FaultSpec]:
    """Several ``--fault`` arguments -> one spec per stream (a stream given twice is an error)."""
    out: dict[str, FaultSpec] = {}
    for t in texts:
        spec = parse_fault_spec(t)
        if spec.stream in out:
            raise ScenarioError(_SOURCE, "stream", f"{spec.stream!r} given twice; one --fault per stream")
        out[spec.stream] = spec
    return out


def stream_seed(spec: FaultSpec, base_seed: int, index: int) -> int:
    """The RNG seed of one stream instance: the spec's own seed, else the scenario's, mixed with
    the instance (UAV) index and the stream, so every agent draws its own independent faults."""
    s = spec.seed if spec.seed is not None else base_seed
    return (int(s) * 1_000_003 + int(index) * 7919 + FAULT_STREAMS.index(spec.stream)) & 0x7FFFFFFF


class FaultInjector:
    """Drop / delay / jitter one stream's datagrams (see the module docstring).

    ``offer(item, arrival_s)`` takes a datagram as it arrived; ``release(now_s)`` returns the
    datagrams due by ``now_s`` as ``(release_s, item)`` in release order (``release_s`` <=
    ``now_s``, the time it would have arrived). With an inactive spec every offered datagram
    is due at once, unchanged. ``counters``: offered, dropped, delayed (kept with a delay > 0),
    released; ``offered == dropped + released + pending`` at all times.
    """

    def __init__(self, spec: FaultSpec, seed: int = 0) -> None:
        self.spec = spec
        self._rng = random.Random(seed)
        self._drop = float(spec.drop)
        self._delay_s = spec.delay_ms * 1e-3
        self._jitter_s = spec.jitter_ms * 1e-3
        self._heap: list[tuple[float, int, object]] = []
        self._order = 0  # ties (same release time) keep arrival order
        self.counters = {"offered": 0, "dropped": 0, "delayed": 0, "released": 0}

    @property
    def pending(self) -> int:
        return len(self._heap)

    def offer(self, item: object, arrival_s: float) -> bool:
        """Take one datagram; returns False if the fault dropped it."""
        c = self.counters
        c["offered"] += 1
        rng = self._rng
        if self._drop > 0.0 and rng.random() < self._drop:
            c["dropped"] += 1
            return False
        lag = self._delay_s + (rng.random() * self._jitter_s if self._jitter_s > 0.0 else 0.0)
        if lag > 0.0:
            c["delayed"] += 1
        heapq.heappush(self._heap, (arrival_s + lag, self._order, item))
        self._order += 1
        return True

    def release(self, now_s: float) -> list[tuple[float, object]]:
        """The datagrams due by ``now_s``, earliest first, as (release time, datagram)."""
        out = []
        h = self._heap
        while h and h[0][0] <= now_s:
            t, _, item = heapq.heappop(h)
            out.append((t, item))
        self.counters["released"] += len(out)
        return out
