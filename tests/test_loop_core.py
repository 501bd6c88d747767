"""A CPU of its own for the lockstep loop's polling thread (controller_node.node.loop_core,
ZenohBench(loop_cpu=N), controller-node run --loop-cpu N)."""

from __future__ import annotations

import os
import sys
import threading

import pytest
from helpers import ROOT

from controller_node.node.loop_core import LoopCore, checked_loop_cpu

CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
needs_two = pytest.mark.skipif(len(CPUS) < 2 or not os.path.isdir("/proc/self/task"),
                               reason="needs Linux and two CPUs this process may run on")


def _masks() -> dict[int, set]:
    out = {}
    for t in os.listdir("/proc/self/task"):
        try:
            out[int(t)] = os.sched_getaffinity(int(t))
        except OSError:
            pass
    return out


@needs_two
def test_checked_loop_cpu_takes_a_cpu_of_this_process_and_says_what_is_wrong():
    assert checked_loop_cpu(None, 0.005) is None
    assert checked_loop_cpu(CPUS[-1], 0.005) == CPUS[-1]
    for bad in (True, 1.5, "0", -1):
        with pytest.raises(ValueError, match="must be a CPU number"):
            checked_loop_cpu(bad, 0.005)
    with pytest.raises(ValueError, match=rf"--loop-cpu {CPUS[-1] + 1}: not among the CPUs this process may run on"):
        checked_loop_cpu(CPUS[-1] + 1, 0.005, "--loop-cpu")
    with pytest.raises(ValueError, match="needs busy polling"):
        checked_loop_cpu(CPUS[0], 0.0)


@needs_two
def test_checked_loop_cpu_refuses_a_process_on_one_cpu(procs):
    code = ("import os; os.sched_setaffinity(0, {%d}); from controller_node.node.loop_core import checked_loop_cpu\n"
            "try:\n    checked_loop_cpu(%d, 0.005)\nexcept ValueError as e:\n    print(e)" % (CPUS[0], CPUS[0]))
    out = procs.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert "may run on one CPU only" in out.stdout, out.stdout + out.stderr


@needs_two
def test_loop_core_gives_the_calling_thread_its_cpu_alone_and_restores_every_thread():
    cpu = CPUS[0]
    stop = threading.Event()
    started = threading.Event()
    late: list[int] = []

    def idle():
        started.set()
        stop.wait(30)

    go = threading.Event()
    spawned = threading.Event()

    def spawner():              # a thread that starts another one during the block, as Zenoh's may
        go.wait(30)
        if stop.is_set():
            return
        th = threading.Thread(target=lambda: (late.append(threading.get_native_id()), spawned.set(), stop.wait(30)))
        th.start()
        threads.append(th)

    threads = [threading.Thread(target=idle) for _ in range(3)] + [threading.Thread(target=spawner)]
    for th in threads:
        th.start()
    started.wait(5)
    before = _masks()
    me = threading.get_native_id()
    try:
        with LoopCore(cpu):
            inside = _masks()
            assert inside[me] == {cpu}
            assert all(cpu not in cpus for tid, cpus in inside.items() if tid != me), inside
            go.set()
            assert spawned.wait(5)
            assert cpu not in os.sched_getaffinity(late[0])     # inherited from a thread off the CPU
        after = _masks()
        for tid, cpus in before.items():
            if tid in after:
                assert after[tid] == cpus, (tid, cpus, after[tid])
        assert os.sched_getaffinity(late[0]) == before[me]        # widened to the process's CPUs again
    finally:
        stop.set()
        go.set()
        for th in list(threads):
            th.join(5)


@needs_two
def test_loop_core_refuses_a_thread_that_may_not_run_on_its_cpu():
    errors = []

    def body():
        os.sched_setaffinity(0, {CPUS[1]})
        try:
            with LoopCore(CPUS[0]):
                pass
        except ValueError as exc:
            errors.append(str(exc))

    th = threading.Thread(target=body)
    th.start()
    th.join(5)
    assert errors and "the polling thread may run on" in errors[0]
    assert os.sched_getaffinity(0) == set(CPUS)       # nothing was changed for the others


def _run(procs, *args):
    return procs.run([sys.executable, "-m", "controller_node", "run", "--plant", "cases/vehicle_steering.toml",
                      "--wait", "0.1", "--out", os.devnull, *args],
                     capture_output=True, text=True, cwd=ROOT, timeout=60)


@pytest.mark.parametrize("args, needle", [
    (["--loop-cpu", "x"], "not a CPU number"),
    (["--loop-cpu", "-1"], "must be >= 0"),
    (["--loop-cpu", "4096"], "--loop-cpu 4096: not among the CPUs"),
    (["--loop-cpu", "0", "--busy-poll-ms", "0"], "--loop-cpu needs busy polling"),
])
def test_loop_cpu_flag_is_checked_before_anything_runs(procs, args, needle):
    """A bad --loop-cpu is one line on stderr and status 2, before any session opens."""
    if len(CPUS) < 2 and needle.startswith("--loop-cpu "):
        pytest.skip("needs two CPUs: on one, the CLI refuses --loop-cpu for that first")
    out = _run(procs, *args)
    assert out.returncode == 2, out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr


@needs_two
def test_a_second_loop_core_at_once_pins_nothing_and_says_so(caplog):
    """One LoopCore per process at a time: a second one, entered while the first holds its CPU,
    leaves every thread as it is (its caller then polls with yields) and logs why."""
    inside, release, done = threading.Event(), threading.Event(), threading.Event()
    first_mask = []

    def first():
        with LoopCore(CPUS[0]) as core:
            first_mask.append((core.pinned, os.sched_getaffinity(0)))
            inside.set()
            release.wait(10)
        done.set()

    th = threading.Thread(target=first)
    th.start()
    try:
        assert inside.wait(5)
        mine = os.sched_getaffinity(0)
        with caplog.at_level("WARNING", logger="controller_node"):
            with LoopCore(CPUS[-1]) as second:
                assert not second.pinned and os.sched_getaffinity(0) == mine
        assert "another lockstep loop of this process holds a loop CPU" in caplog.text
        assert first_mask == [(True, {CPUS[0]})]
    finally:
        release.set()
        th.join(5)
    assert done.is_set() and os.sched_getaffinity(0) == set(CPUS)
    with LoopCore(CPUS[0]) as again:          # free again once the first has ended
        assert again.pinned
