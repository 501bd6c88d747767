"""Loop latency beside Zenoh's own floor, in one run (`make bench`, section ``latency``).

    python benchmarks/bench_latency.py [--rounds 10] [--pings 200] [--rt-steps 12]

* floor: a raw pub/sub ping-pong between two Python processes, set up as the nodes are (peer
  mode, explicit 127.0.0.1 endpoints, multicast scouting off, express publishers with
  congestion control DROP). The echo process republishes each ping from its subscriber
  callback; this process sends the next ping from its pong callback and times each round trip.
  A payload of about the size of a plant state.
* lockstep loop: the vehicle case's 0.3 degree contract, one loop of 34 steps per round; the bench
  times each step from the state it publishes to the command it receives
  (BenchReport.latency_median / latency_p99; the median over the loops of each). Target: median
  at most 2x the floor. The rounds interleave the ping-pongs and the loops (all processes stay
  up), so that they see the same machine state. Also printed: the same ping-pong with a hand-off to each side's main
  thread (a queue), the way the loop ran before it stepped in the subscriber callback; the same loop with
  ``--busy-poll-ms 0``, and with ``--loop-cpu`` (the controller's polling thread alone on the first CPU, the
  actuator node on the others; where this process may run on two CPUs or more), each beside the floor.
* one ControlLoop.step in this process, back to back, after spinning 300 us (without and with
  sched_yield, as the pollers spin) and after sleeping 300 us: what a core that sleeps between
  two messages costs (why both nodes busy-poll); and the same for the controller's codec path
  around the step (the state's decode and tag, the command's tag and encoding).
* real-time loop: the same contract on a ``--realtime`` bench (T_s = 0.3 s on the wall clock),
  ``--rt-steps`` steps; its deadline misses (BenchReport.deadline_misses) and missing commands.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from casestudy.processes import free_port, start_actuator, stop  # noqa: E402
from protocol.session import make_config, open_session  # noqa: E402
from protocol.trace import ON as TRACE  # noqa: E402
from protocol.trace import mark

ECHO = r'''
import queue, sys, threading
sys.path.insert(0, sys.argv[2])
import zenoh
from protocol.session import make_config, open_session
s = open_session(make_config(None, [f"tcp/127.0.0.1:{sys.argv[1]}"], []))
pub = s.declare_publisher(sys.argv[4] + "/pong", congestion_control=zenoh.CongestionControl.DROP, express=True)
if sys.argv[3] == "callback":      # echo from the subscriber callback
    sub = s.declare_subscriber(sys.argv[4] + "/ping", lambda sample: pub.put(sample.payload.to_bytes()))
elif sys.argv[3] == "poll":        # a thread polls a FIFO channel, as both nodes' loops do: for
    import os, time                # 5 ms after each message without sleeping, then it blocks
    sub = s.declare_subscriber(sys.argv[4] + "/ping", zenoh.handlers.FifoChannel(64))
    def echo():
        h, until = sub.handler, 0.0
        try:
            while True:
                sample = h.try_recv()
                if sample is None:
                    if time.monotonic() < until:
                        os.sched_yield()
                        continue
                    sample = h.recv()
                pub.put(sample.payload.to_bytes())
                until = time.monotonic() + 0.005
        except zenoh.ZError:           # undeclared (below): done
            pass
    poller = threading.Thread(target=echo, daemon=True)
    poller.start()
else:                              # hand each ping to the main thread, which echoes it
    q = queue.SimpleQueue()
    sub = s.declare_subscriber(sys.argv[4] + "/ping", lambda sample: q.put(sample.payload.to_bytes()))
    def echo():
        while True:
            pub.put(q.get())
    threading.Thread(target=echo, daemon=True).start()
print("serving", flush=True)
sys.stdin.read()
# the poller must not be blocked in recv() when the interpreter finalizes (glibc aborts it there)
sub.undeclare()
if sys.argv[3] == "poll":
    poller.join(5)
s.close()
'''

PAYLOAD = bytes(220)          # about a plant state of the vehicle case with its tag


class PingPong:
    """The raw ping-pong against one echo process. ``mode`` "callback": each side answers from its
    subscriber callback (Zenoh and Python's callback, nothing else); "main": each side hands the
    message from the callback to its main thread (a queue), which publishes; "poll": the echo
    polls a FIFO channel without sleeping (what both nodes do in a lockstep loop), this side
    answers in its callback."""

    def __init__(self, mode: str, key: str):
        import queue

        import zenoh

        self.mode, self.key = mode, key
        port = free_port()
        self.echo = subprocess.Popen([sys.executable, "-c", ECHO, str(port), str(ROOT), mode, key],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert "serving" in self.echo.stdout.readline()
        self.s = open_session(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
        self.pub = self.s.declare_publisher(f"{key}/ping", congestion_control=zenoh.CongestionControl.DROP,
                                            express=True)
        self.q = queue.SimpleQueue()
        self._on = None
        self.sub = self.s.declare_subscriber(f"{key}/pong", self._pong)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:                  # until the two peers see each other
            self.pub.put(PAYLOAD)
            try:
                self.q.get(timeout=0.05)
                break
            except queue.Empty:
                pass
        time.sleep(0.1)
        while not self.q.empty():
            self.q.get()
        self.measure(50)                                    # warm up

    def _pong(self, sample) -> None:
        on = self._on
        if on is not None:
            on(sample)
        else:
            self.q.put(sample.payload.to_bytes())

    def measure(self, n: int) -> list[float]:
        """``n`` round trips, in seconds. With ``CASCADE_TRACE=1`` (benchmarks/trace_loop.py
        --floor), the callback modes write a kernel trace marker as each ping leaves (F_send)
        and as its pong arrives (F_recv), outside the timed interval."""
        times: list[float] = []
        if self.mode == "main":       # "poll": this side as in "callback"
            for _ in range(n):
                t = time.perf_counter()
                self.pub.put(PAYLOAD)
                self.q.get(timeout=5)
                times.append(time.perf_counter() - t)
            return times
        done = threading.Event()
        sent = [0.0]

        def on_pong(sample):
            times.append(time.perf_counter() - sent[0])
            if TRACE:
                mark("F_recv")
            if len(times) >= n:
                self._on = None
                done.set()
                return
            if TRACE:
                mark("F_send")
            sent[0] = time.perf_counter()
            self.pub.put(PAYLOAD)

        self._on = on_pong
        if TRACE:
            mark("F_send")
        sent[0] = time.perf_counter()
        self.pub.put(PAYLOAD)
        if not done.wait(30):
            raise RuntimeError("ping-pong stalled (a ping or pong was lost)")
        return times

    def close(self) -> None:
        self.sub.undeclare()
        self.s.close()
        self.echo.stdin.close()
        try:
            self.echo.wait(10)
        except subprocess.TimeoutExpired:
            self.echo.kill()
            self.echo.wait(5)


class Loops:
    """An actuator node (lockstep or real time) with the vehicle case's 0.3 degree contract
    agreed; :meth:`run` runs closed loops and returns the bench's reports."""

    def __init__(self, realtime: bool, busy_poll_ms: float = 5.0, loop_cpu: int | None = None):
        from controller_node.core.mpc.mpc import MPC
        from controller_node.core.negotiation import negotiate
        from controller_node.design.case import load_case
        from controller_node.node.bench import ZenohBench
        from controller_node.node.remote import ZenohActuatorPort
        from protocol.keys import Keys
        from protocol.session import wait_for_liveliness

        cases = ROOT / "cases"
        self.case = case = load_case(cases / "vehicle_steering.toml")
        keys = Keys()
        port = free_port()
        # with loop_cpu (the controller's --loop-cpu), the actuator node runs on the other CPUs
        cpus = None if loop_cpu is None else os.sched_getaffinity(0) - {loop_cpu}
        self.act = start_actuator(port, cases / "steering_actuator.toml", cases / "vehicle_steering.toml",
                                  extra=(["--realtime"] if realtime else []) + ["--busy-poll-ms", f"{busy_poll_ms:g}"],
                                  cpus=cpus)
        self.s = open_session(make_config(None, ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
        assert wait_for_liveliness(self.s, keys.liveliness, 10)
        self.model = case.plant.sampled(case.ts).incremental()
        p = ZenohActuatorPort(self.s, keys, timeout=5)
        self.neg = negotiate(p, self.model, case.y_max, case.u_max, case.du_max_list[2])
        p.accept(self.neg.contract)
        self.mpc = MPC(self.neg.constraints, self.neg.rci.C, case.Q, case.R, case.horizon)
        self.bench = ZenohBench(self.s, keys, timeout=5, busy_poll=busy_poll_ms / 1000, loop_cpu=loop_cpu)
        self.bench.bind(p.controller_id, p.session_key)
        self.n = 0

    def control_loop(self):
        """A fresh ControlLoop on the agreed contract."""
        from controller_node.core.loop import ControlLoop
        from controller_node.core.mpc.target import TargetCalculator

        case, c = self.case, self.neg.contract
        return ControlLoop(self.mpc, self.model, case.reference, TargetCalculator(self.model, self.mpc.C, case.references),
                           c.u_lo, c.u_hi, case.ts)

    def run(self, loops: int, steps: int) -> list:
        from controller_node.core.loop import drive

        reports = []
        for _ in range(loops):
            loop = self.control_loop()
            loop_id = f"lat-{self.n}"
            self.n += 1
            drive(loop, self.bench, loop_id, steps)
            reports.append(self.bench.report(loop_id))
        return reports

    def close(self) -> None:
        self.bench.close()
        self.s.close()
        stop(self.act)


def cold_step(loops: Loops, steps: int = 300, gap: float = 300e-6) -> dict[str, float]:
    """Median time of one ControlLoop.step (``loops``' contract, in this process) after ``gap``
    seconds of sleeping, of spinning, of spinning with ``os.sched_yield`` (as the nodes' pollers
    do), and of nothing between the steps: what a core that sleeps between two messages costs
    the next step."""
    from protocol.auth import loop_tags, new_session_key, tag_ok
    from protocol.codec import decode_plant_state, encode_command, encode_state

    A, B = loops.model.sampled.A_m, loops.model.sampled.B_m   # the sampled plant (5)
    tags = loop_tags(new_session_key(), "cold-step")
    out = {}
    for mode in ("warm", "sleep", "spin", "yield"):
        times, codec, loop, x = [], [], None, None
        for k in range(steps):
            if k % 34 == 0:
                loop, x = loops.control_loop(), np.zeros(A.shape[0])
            if mode == "sleep":
                time.sleep(gap)
            elif mode == "spin":
                end = time.perf_counter() + gap
                while time.perf_counter() < end:
                    pass
            elif mode == "yield":
                end = time.perf_counter() + gap
                while time.perf_counter() < end:
                    os.sched_yield()
            xl, vl = x.tolist(), loop.v.tolist()
            data = encode_state("cold-step", k, k % 34, k * 0.3, xl, vl, tags.state(k, k % 34, k * 0.3, xl, vl))
            t = time.perf_counter()
            # the controller's codec path on a state: its fast decode and tag, then the command's
            d = decode_plant_state(data)
            tag_ok(tags.state(d["seq"], d["k"], d["t"], d["x_p"], d["u_held"]), d["auth"])
            t1 = time.perf_counter()
            u = loop.step(k % 34, xl, vl)     # the lists, as the Zenoh loop passes them
            t2 = time.perf_counter()
            ul = u.tolist()
            encode_command("cold-step", k, k % 34, ul, tags.command(k, k % 34, ul))
            t3 = time.perf_counter()
            times.append(t2 - t1)
            codec.append((t1 - t) + (t3 - t2))
            x = A @ x + B @ u
        out[mode] = statistics.median(times)
        out[mode + "-codec"] = statistics.median(codec)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10, help="rounds of: pings of each kind, then one loop")
    ap.add_argument("--pings", type=int, default=200, help="round trips of each ping-pong per round")
    ap.add_argument("--rt-steps", type=int, default=12)
    args = ap.parse_args(argv)
    from protocol.cli import pin_blas_threads

    pin_blas_threads()      # as both nodes do (make bench does it as well)
    trips = {m: [] for m in ("callback", "main", "poll")}
    reps = {"loop-polled": [], "loop-callback": []}
    pp = {m: PingPong(m, f"latency/{m}") for m in trips}
    loops = {"loop-polled": Loops(realtime=False), "loop-callback": Loops(realtime=False, busy_poll_ms=0)}
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cpus) >= 2:      # --loop-cpu: the loop's polling thread alone on the first CPU
        loops["loop-cpu"] = Loops(realtime=False, loop_cpu=cpus[0])
        reps["loop-cpu"] = []
    try:
        for _ in range(args.rounds):          # interleaved, so that all of them see the same machine state
            for m, p in pp.items():
                trips[m] += p.measure(args.pings)
            for name, lp in loops.items():
                reps[name] += lp.run(1, 34)
        cs = cold_step(loops["loop-polled"])
    finally:
        for lp in loops.values():
            lp.close()
        for p in pp.values():
            p.close()
    stats = {m: (statistics.median(v), float(np.percentile(v, 99))) for m, v in trips.items()}
    for name, rs in reps.items():
        stats[name] = (statistics.median(r.latency_median for r in rs), statistics.median(r.latency_p99 for r in rs))
    pinned = "loop-cpu" in stats
    n = len(reps["loop-polled"])
    print(f"Loop latency beside Zenoh's floor, one run, {args.rounds} interleaved rounds "
          "(target: lockstep median <= 2x the floor)")
    print(f"  {'':78} {'median':>8} {'p99':>8}")
    rows = [(f"raw pub/sub ping-pong, callback to callback (the floor, {len(trips['callback'])} trips)", "callback"),
            (f"raw pub/sub ping-pong, via each side's main thread ({len(trips['main'])} trips)", "main"),
            (f"raw pub/sub ping-pong, the echo polls its channel ({len(trips['poll'])} trips)", "poll"),
            (f"lockstep loop, state published -> command received, busy polling ({n} x 34)", "loop-polled"),
            (f"lockstep loop, the same with --busy-poll-ms 0 on both nodes ({n} x 34)", "loop-callback")]
    if pinned:
        rows.append((f"lockstep loop, busy polling, --loop-cpu {cpus[0]} (actuator node on the other CPUs) "
                     f"({n} x 34)", "loop-cpu"))
    for label, key in rows:
        med, p99 = stats[key]
        print(f"  {label:78} {med * 1e6:6.0f}us {p99 * 1e6:6.0f}us")
    (f_med, f_p99), (q_med, q_p99) = stats["callback"], stats["poll"]
    (l_med, l_p99), (c_med, c_p99) = stats["loop-polled"], stats["loop-callback"]
    print(f"  lockstep / floor: median {l_med / f_med:.2f}x, p99 {l_p99 / f_p99:.2f}x   "
          f"(without busy polling: median {c_med / f_med:.2f}x, p99 {c_p99 / f_p99:.2f}x)")
    if pinned:
        p_med, p_p99 = stats["loop-cpu"]
        print(f"  lockstep with --loop-cpu {cpus[0]} / floor: median {p_med / f_med:.2f}x, p99 {p_p99 / f_p99:.2f}x   "
              f"(against busy polling alone: {p_med / l_med:.2f}x)")
    else:
        print("  (--loop-cpu not measured: this process may run on one CPU only)")
    print(f"  lockstep / ping-pong with a polling echo: median {l_med / q_med:.2f}x, p99 {l_p99 / q_p99:.2f}x")
    print("  (loop: the median over the loops of each loop's median and of each loop's p99; busy polling keeps a "
          "core busy while a loop runs, see --busy-poll-ms)")
    print(f"  one ControlLoop.step in one process: {cs['warm'] * 1e6:.0f} us back to back, "
          f"{cs['spin'] * 1e6:.0f} us after spinning 300 us ({cs['yield'] * 1e6:.0f} us with sched_yield), "
          f"{cs['sleep'] * 1e6:.0f} us after sleeping 300 us "
          f"({cs['sleep'] / cs['spin']:.1f}x: what busy polling saves each step); its codec path (the state's decode "
          f"and tag, the command's tag and encoding) {cs['warm-codec'] * 1e6:.1f}, {cs['spin-codec'] * 1e6:.1f} "
          f"({cs['yield-codec'] * 1e6:.1f}), {cs['sleep-codec'] * 1e6:.1f} us")
    rt = Loops(realtime=True)
    try:
        r = rt.run(1, args.rt_steps)[0]
    finally:
        rt.close()
    print(f"  real-time loop (vehicle case, 0.3 degree contract, T_s = 0.3 s on the wall clock, {r.steps} steps): "
          f"{r.deadline_misses} deadline misses, {r.missing_commands} missing commands; "
          f"latency median {r.latency_median * 1e6:.0f} us, p99 {r.latency_p99 * 1e6:.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
