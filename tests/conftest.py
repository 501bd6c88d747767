import os
import sys
import uuid
from pathlib import Path

import pytest
from hypothesis import settings

# tests/helpers.py is imported as a plain module
sys.path.insert(0, str(Path(__file__).resolve().parent))

import processes  # noqa: E402

# CI (CI=true, as .ci/run is called) replays the same examples every run, so that a landing is
# reproducible; a developer's run explores new ones. HYPOTHESIS_PROFILE overrides either way.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "dev"))


# --- processes: owned, marked, none left behind ---------------------------------------------------
# Every process a test starts carries CASCADE_TEST_OWNER=<session>/<worker> in its environment
# (tests/processes.py). After each test module and at the end of each worker's session, any
# process still carrying this worker's token that no open owner holds is killed and the run fails;
# at the very end the controller (under xdist) does the same for the whole session's token.

_blas_limits = None


def pytest_configure(config):
    # one BLAS thread in the test process, as in the nodes (protocol.cli.pin_blas_threads): for
    # these small matrices a second OpenBLAS thread only adds hand-over waits, and two workers'
    # spinning BLAS threads on two cores slow each other down (an expm: ~8 ms instead of ~0.1 ms).
    # In-process only: the processes the tests start set up their own (and a test checks they do).
    global _blas_limits
    import numpy  # noqa: F401  (loads numpy's OpenBLAS)
    import scipy.linalg  # noqa: F401  (loads scipy's)
    from threadpoolctl import threadpool_limits

    _blas_limits = threadpool_limits(1)
    if hasattr(config, "workerinput"):
        config._cascade_token = f"{config.workerinput['cascade_token']}/{config.workerinput['workerid']}"
    else:
        config._cascade_session = uuid.uuid4().hex[:16]
        config._cascade_token = f"{config._cascade_session}/main"


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node):
    """xdist controller: each worker gets the session's token."""
    node.workerinput["cascade_token"] = node.config._cascade_session


def _report_survivors(where: str, exclude=()) -> str | None:
    found = processes.survivors(processes.TOKEN, exclude=exclude)
    if not found:
        return None
    processes.kill_survivors(found)
    return (f"{len(found)} process(es) started by the tests still ran {where} (killed now):\n"
            + "\n".join(f"  pid {pid}: {cmd}" for pid, cmd in sorted(found.items())))


@pytest.fixture(scope="session", autouse=True)
def _no_process_left_in_the_session(request):
    token = request.config._cascade_token
    saved = os.environ.get(processes.MARKER)
    processes.TOKEN = token
    os.environ[processes.MARKER] = token     # also what a test starts without an owner inherits
    yield
    processes.ForkServer.shutdown()
    if saved is None:
        os.environ.pop(processes.MARKER, None)
    else:
        os.environ[processes.MARKER] = saved
    left = _report_survivors("at the end of the session")
    if left:
        pytest.fail(left, pytrace=False)


@pytest.fixture(scope="module", autouse=True)
def _no_process_left_by_the_module(request):
    yield
    left = _report_survivors(f"after {request.node.nodeid}", exclude=processes.live_pids())
    if left:
        pytest.fail(left, pytrace=False)


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    """The xdist controller, after its workers have stopped: nothing of the session's left."""
    config = session.config
    if hasattr(config, "workerinput") or not hasattr(config, "_cascade_session"):
        return
    found = processes.survivors(config._cascade_session + "/", prefix=True)
    if found:
        processes.kill_survivors(found)
        tr = config.pluginmanager.get_plugin("terminalreporter")
        msg = (f"{len(found)} process(es) started by the tests outlived the session (killed now):\n"
               + "\n".join(f"  pid {pid}: {cmd}" for pid, cmd in sorted(found.items())))
        if tr is not None:
            tr.write_line(msg, red=True)
        else:
            print(msg, file=sys.stderr)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture
def procs(request):
    """The processes of one test (tests/processes.py): all stopped at its teardown."""
    with processes.Processes(request.node.nodeid) as owner:
        yield owner


@pytest.fixture(scope="module")
def module_procs(request):
    """The processes a test module shares (e.g. one actuator node its tests only query)."""
    with processes.Processes(request.node.nodeid) as owner:
        yield owner


# --- the order of the files: the longest first ---------------------------------------------------------
# make test hands whole files to two xdist workers (--dist loadfile --no-loadscope-reorder), in
# collection order, each to the first worker free. The longest going first, the last ones are
# short and the two workers end together (xdist's own reordering, by number of tests, sent
# test_shipped_cases, 12 tests and ~50 s, among the last). Seconds measured on two cores (make
# test, 2 workers); a file not listed counts as short. A hint only: any order runs the same tests.
FILE_SECONDS = {
    "test_shipped_cases.py": 50, "test_resume.py": 50, "test_disclosure.py": 41, "test_faults.py": 39, "test_intersample.py": 38,
    "test_codec.py": 26, "test_sessions.py": 40, "test_fuzz.py": 25, "test_invariance.py": 21,
    "test_case_study.py": 18, "test_implicit.py": 18, "test_nodes.py": 17, "test_polytope.py": 15,
    "test_load.py": 13, "test_cli.py": 12, "test_substitution.py": 12, "test_view.py": 12,
    "test_switching_loop.py": 11, "test_config_fuzz.py": 11, "test_cases_over_zenoh.py": 11,
    "test_composition.py": 10, "test_deploy.py": 10, "test_security.py": 10, "test_privacy.py": 9,
    "test_select.py": 8, "test_error_sets.py": 6,
}


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: -FILE_SECONDS.get(item.path.name, 0))      # stable: a file stays whole


# --- tests that change the machine run only when asked for ------------------------------------------

def pytest_runtest_setup(item):
    for mark in item.iter_markers("privileged"):
        var, why = mark.args
        if os.environ.get(var) != "1":
            pytest.skip(f"{why}; runs only when asked for: {var}=1 pytest -m privileged {item.nodeid} "
                        f"(make test-privileged runs each alone)")
        if hasattr(item.config, "workerinput"):
            pytest.skip(f"{why}: run it alone, without -n (make test-privileged)")
