"""Where a lockstep step's latency goes: the nodes' stages and Zenoh's threads, from the kernel's trace.

    sudo python benchmarks/trace_loop.py [--loops 3] [--steps 34] [--keep trace.txt]

Needs root and tracefs mounted at /sys/kernel/tracing (``mount -t tracefs nodev /sys/kernel/tracing``
first if it is not: this script mounts nothing). Runs the vehicle case's
0.3 degree contract as ``make bench``'s latency section does (an actuator node with a lockstep
bench, this process the controller, busy polling on both), with ``CASCADE_TRACE=1`` in both
processes (protocol.trace: a marker at each stage of a step) and the scheduler's switch and
wakeup events on. Prints, over the complete steps (every stage seen, in order):

* the median of each stage: the state's hop (bench put -> controller), the controller's decode,
  tag check, step, encoding, put, and the command's hop (controller put -> bench);
* for each hop, how many context switches it took and the threads that ran, most common first
  (``tx-0 > net-0 > rx-1``: Zenoh's runtime threads of either node, python: a node's poller).

With ``--floor N``, also N round trips of make bench's floor (the raw ping-pong, callback to
callback) under the same tracing, and the threads they pass through.

The markers and events cost a few microseconds each, so the traced loop is slower than an
untraced one (``make bench``); the shares are what to read. Leaves the tracing as it found it.
Exit status 2 when it cannot trace here. docs/latency.md explains the figures.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

TRACEFS = Path("/sys/kernel/tracing")
EVENTS = ("sched/sched_switch", "sched/sched_wakeup")
LINE = re.compile(r"^\s*(.+?)-(\d+)\s+\[(\d+)\]\s+\S+\s+(\d+\.\d+): (\w+): (.*)$")
SWITCH_NEXT = re.compile(r"next_comm=(.+?) next_pid=(\d+)")


def tracefs_ready() -> str | None:
    """None if the kernel's trace can be used here as it is, else why not. Only looks: it mounts
    nothing and changes no setting."""
    if os.geteuid() != 0:
        return "needs root (the kernel's trace is root's)"
    if not (TRACEFS / "trace_marker").exists():
        return f"no tracefs at {TRACEFS} (mount it first: mount -t tracefs nodev {TRACEFS})"
    if not os.access(TRACEFS / "trace_marker", os.W_OK) or not os.access(TRACEFS / "tracing_on", os.W_OK):
        return f"tracefs at {TRACEFS} is not writable here"
    return None


def _write(name: str, value: str) -> None:
    (TRACEFS / name).write_text(value)


def _read(name: str) -> str:
    return (TRACEFS / name).read_text().strip()


def parse(text: str, tids: set[int]):
    """(markers, switches) of the threads ``tids``: markers as (time, label), switches as (time,
    name of the thread switched to), both in time order."""
    marks, switches = [], []
    for line in text.splitlines():
        m = LINE.match(line)
        if m is None or int(m.group(2)) not in tids and m.group(5) != "sched_switch":
            continue
        t, event, rest = float(m.group(4)), m.group(5), m.group(6)
        if event == "tracing_mark_write":
            marks.append((t, rest.strip()))
        elif event == "sched_switch":
            n = SWITCH_NEXT.search(rest)
            if n is not None and int(n.group(2)) in tids:
                switches.append((t, n.group(1)))
    return marks, switches


def steps_of(marks, stages):
    """The complete steps: dicts label -> time, every stage in order between a B_pub and the
    next B_recv; and how many began but were not complete."""
    out, cur, partial = [], None, 0
    for t, label in marks:
        if label == stages[0]:
            if cur is not None:
                partial += 1
            cur = {label: t}
            continue
        if cur is None or label not in stages:
            continue
        want = stages[len(cur)]
        if label != want:                  # a stage missing (a state off the short lane): drop it
            partial += 1
            cur = None
            continue
        cur[label] = t
        if len(cur) == len(stages):
            out.append(cur)
            cur = None
    return out, partial


def chain(switches, t0: float, t1: float) -> tuple[str, ...]:
    """The threads switched to in (t0, t1), consecutive repeats merged."""
    names: list[str] = []
    for t, name in switches:
        if t0 < t < t1 and (not names or names[-1] != name):
            names.append(name)
    return tuple(names)


def _traced(run, pids):
    """Run ``run()`` with the tracing on, from an empty trace: (its result, the trace's text, the
    thread ids of the processes ``pids``)."""
    _write("tracing_on", "0")
    _write("trace", "")
    _write("tracing_on", "1")
    try:
        result = run()
    finally:
        _write("tracing_on", "0")
    tids = {int(t) for pid in pids for t in os.listdir(f"/proc/{pid}/task")}
    return result, (TRACEFS / "trace").read_text(), tids


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loops", type=int, default=3, help="traced loops (default 3)")
    ap.add_argument("--steps", type=int, default=34, help="steps per loop (default 34, the vehicle case's)")
    ap.add_argument("--floor", type=int, default=0, metavar="N",
                    help="also trace N round trips of the raw ping-pong floor (default 0: none)")
    ap.add_argument("--keep", type=Path, help="also write the raw trace here")
    ap.add_argument("--loop-cpu", type=int, metavar="N",
                    help="the controller's polling thread alone on CPU N (controller-node run --loop-cpu), the "
                         "actuator node on the other CPUs")
    args = ap.parse_args(argv)
    if args.loops < 1 or args.steps < 2 or args.floor < 0:
        ap.error("--loops must be >= 1, --steps >= 2 and --floor >= 0")
    if args.loop_cpu is not None:
        from controller_node.node.loop_core import checked_loop_cpu
        from protocol.cli import BUSY_POLL

        try:
            checked_loop_cpu(args.loop_cpu, BUSY_POLL, "--loop-cpu")     # the busy polling of Loops
        except ValueError as exc:
            ap.error(str(exc))
    why = tracefs_ready()
    if why is not None:
        print(f"trace_loop: cannot trace here: {why}", file=sys.stderr)
        return 2
    # the markers on, before protocol.trace is imported: in this process (the controller) and in
    # the nodes it starts (they inherit the environment); main() only, never at import
    os.environ["CASCADE_TRACE"] = "1"
    from protocol import trace
    from protocol.cli import pin_blas_threads

    if not trace.ON:
        print(f"trace_loop: cannot write {trace.MARKER}", file=sys.stderr)
        return 2
    pin_blas_threads()
    import bench_latency as bl

    saved = {name: _read(name) for name in ("tracing_on", "buffer_size_kb")}
    saved_events = {ev: _read(f"events/{ev}/enable") for ev in EVENTS}
    pp = bl.PingPong("callback", "latency/trace") if args.floor else None
    loops = bl.Loops(realtime=False, loop_cpu=args.loop_cpu)
    floor_text = None
    try:
        loops.run(2, args.steps)                    # warm up, untraced
        _write("buffer_size_kb", str(max(int(saved["buffer_size_kb"]), 16384)))
        for ev in EVENTS:
            _write(f"events/{ev}/enable", "1")
        if pp is not None:
            # (PingPong.measure marks each ping's F_send and each pong's F_recv when tracing)
            _, floor_text, floor_tids = _traced(lambda: pp.measure(args.floor), (os.getpid(), pp.echo.pid))
        reports, text, tids = _traced(lambda: loops.run(args.loops, args.steps), (os.getpid(), loops.act.pid))
    finally:
        for ev in EVENTS:
            _write(f"events/{ev}/enable", saved_events[ev])
        _write("buffer_size_kb", saved["buffer_size_kb"])
        _write("tracing_on", saved["tracing_on"])
        loops.close()
        if pp is not None:
            pp.close()
    if args.keep is not None:
        args.keep.write_text(text if floor_text is None else floor_text + text)
    marks, switches = parse(text, tids)
    stages = trace.STAGES
    steps, partial = steps_of(marks, stages)
    if not steps:
        print(f"trace_loop: no complete step among {len(marks)} markers ({partial} partial)", file=sys.stderr)
        return 1
    med = lambda a, b: statistics.median((s[b] - s[a]) * 1e6 for s in steps)   # noqa: E731
    print(f"One lockstep step, traced: {len(steps)} complete steps of {args.loops} x {args.steps} "
          f"({partial} partial); the loop's own latency median while traced: "
          f"{statistics.median(r.latency_median for r in reports) * 1e6:.0f} us")
    names = {("B_pub", "C_got"): "state's hop: bench put -> controller poller",
             ("C_got", "C_dec"): "controller: payload and fast decode (codec.decode_plant_state)",
             ("C_dec", "C_tag"): "controller: the state's tag (auth.LoopTags)",
             ("C_tag", "C_step"): "controller: the step (ControlLoop.step, the MPC's solve)",
             ("C_step", "C_enc"): "controller: the command's tag and encoding",
             ("C_enc", "C_sent"): "controller: Zenoh's put",
             ("C_sent", "B_recv"): "command's hop: after the put -> bench reader"}
    for a, b in zip(stages, stages[1:]):
        print(f"  {names[(a, b)]:66} {med(a, b):7.1f} us")
    print(f"  {'bench put -> command at the bench (what make bench measures)':66} {med('B_pub', 'B_recv'):7.1f} us")
    print(f"  {'of which the controller (arrival -> after its put)':66} {med('C_got', 'C_sent'):7.1f} us")
    for a, b, what in (("B_pub", "C_got", "state's hop"), ("C_enc", "B_recv", "command's hop (with the put)")):
        chains = [chain(switches, s[a], s[b]) for s in steps]
        n = statistics.median(len(c) for c in chains)
        common = Counter(chains).most_common(2)
        print(f"  {what}: median {n:.0f} context switches; most common threads: "
              + "; ".join(f"{' > '.join(c) or '(none)'} ({k} of {len(chains)})" for c, k in common))
    if floor_text is not None:
        fmarks, fswitches = parse(floor_text, floor_tids)
        trips, sent = [], None
        for t, label in fmarks:
            if label == "F_send":
                sent = t
            elif label == "F_recv" and sent is not None:
                trips.append((sent, t))
                sent = None
        chains = [chain(fswitches, a, b) for a, b in trips]
        print(f"The floor, traced: {len(trips)} round trips, median "
              f"{statistics.median(b - a for a, b in trips) * 1e6:.1f} us, "
              f"{statistics.median(len(c) for c in chains):.0f} context switches; most common threads: "
              + " > ".join(Counter(chains).most_common(1)[0][0]))
    return 0


if __name__ == "__main__":
    sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]     # run as a script (sudo python benchmarks/...)
    sys.exit(main())
