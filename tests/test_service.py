"""The process shell (cobot.service.serve) in-process: lines, closes, signals, exit status."""

from __future__ import annotations

import os
import signal

import pytest

from cobot.service import Service, Shell, counters, serve


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_ends_run_then_closes_in_reverse_order_then_says_stopped(capsys, sig):
    done: list[str] = []

    def build(shell: Shell) -> Service:
        shell.stack.callback(done.append, "first declared")
        shell.stack.callback(done.append, "second declared")
        shell.on_signal(lambda: done.append("woken"))

        def run() -> int:
            os.kill(os.getpid(), sig)  # a real signal, handled on this (the main) thread
            assert shell.stop.wait(5.0)
            return 3

        return Service(ready="all set", run=run, stopped=counters(lambda: {"n": len(done)}))

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    assert serve("cobot thing", build, log_level=None) == 3
    assert done == ["woken", "second declared", "first declared"]
    # the stopped line comes after every close: it saw all three entries
    assert capsys.readouterr().out.splitlines() == [
        "cobot thing: ready, all set",
        'cobot thing: stopped, {"n": 3}',
    ]
    assert {s: signal.getsignal(s) for s in before} == before  # handlers restored


def test_a_build_that_returns_a_status_ends_at_once_without_lines(capsys):
    closed: list[bool] = []

    def build(shell: Shell) -> int:
        shell.stack.callback(closed.append, True)
        return 1

    assert serve("cobot thing", build, log_level=None) == 1
    assert closed == [True] and capsys.readouterr().out == ""


def test_no_ready_line_when_stopped_before_ready(capsys):
    def build(shell: Shell) -> Service:
        shell.stop.set()  # as a signal during the build would
        return Service(ready="never said", run=lambda: pytest.fail("ran after a stop"))

    assert serve("cobot thing", build, log_level=None) == 0
    assert capsys.readouterr().out == "cobot thing: stopped\n"
