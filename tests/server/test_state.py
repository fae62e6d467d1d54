"""The session state machine alone: every transition, and the reasons given for illegal ones."""

from __future__ import annotations

import pytest
from cagecap.server.state import SessionInfo, SessionMachine, SessionState, TransitionError


def info(name: str = "t1", record: bool = False) -> SessionInfo:
    return SessionInfo(name, record, 1)


def test_start_stop_cycle_live_and_recording():
    m = SessionMachine()
    assert m.state is SessionState.IDLE
    m.begin_start(info("a"))
    assert m.state is SessionState.STARTING
    assert m.finish_start() is SessionState.LIVE
    assert m.begin_stop().name == "a" and m.state is SessionState.STOPPING
    done = m.finish_stop(5)
    assert done is not None and done.stopped_ns == 5 and m.state is SessionState.IDLE and m.last_session is done
    m.begin_start(info("b", record=True))
    assert m.finish_start() is SessionState.RECORDING


@pytest.mark.parametrize("setup, request_, message", [
    ([], "stop", "no session is running"),
    (["start"], "start", "already starting"),
    (["start", "started"], "start", "already live"),
    (["start"], "stop", "cannot stop while the session is starting"),
    (["start", "started", "stop"], "stop", "cannot stop while the session is stopping"),
    (["start", "started", "stop"], "start", "already stopping"),
    ([], "started", "cannot started while the session is idle"),
])
def test_illegal_transitions_say_why(setup, request_, message):
    m = SessionMachine()
    actions = {"start": lambda: m.begin_start(info()), "started": m.finish_start, "stop": m.begin_stop,
               "stopped": lambda: m.finish_stop(1)}
    for a in setup:
        actions[a]()
    before = m.state
    with pytest.raises(TransitionError, match=message):
        actions[request_]()
    assert m.state is before  # a refused request changes nothing


def test_failure_keeps_the_reason_and_allows_a_new_start():
    m = SessionMachine()
    m.begin_start(info("bad", record=True))
    m.fail("camera cam3 did not start")
    assert m.state is SessionState.ERROR and m.reason == "camera cam3 did not start" and m.session is None
    assert m.last_session is not None and m.last_session.name == "bad"
    with pytest.raises(TransitionError):
        m.begin_stop()
    m.begin_start(info("good"))
    assert m.reason is None and m.finish_start() is SessionState.LIVE
