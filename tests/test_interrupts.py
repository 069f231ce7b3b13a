"""A Ctrl-C at any moment of a command: one line and exit 130, never a traceback, never ignored."""

import importlib.abc
import signal
import sys

import pytest

from comic import entry, interrupts
from comic.agents.train import stop_on_signals


@pytest.fixture
def fresh(monkeypatch):
    """`interrupts.requested` cleared, and SIGINT's handler put back afterwards."""
    monkeypatch.setattr(interrupts, "requested", type(interrupts.requested)())
    old = signal.getsignal(signal.SIGINT)
    yield
    signal.signal(signal.SIGINT, old)


def test_a_swallowed_ctrl_c_of_the_set_up_stops_the_run_at_its_loop(fresh):
    """A SIGINT whose KeyboardInterrupt a garbage-collector callback swallowed ("Exception
    ignored in ...") is raised again where the training loop starts, instead of the run going on."""
    interrupts.install()
    try:
        signal.raise_signal(signal.SIGINT)
    except KeyboardInterrupt:
        pass  # what the callback would have swallowed
    assert interrupts.requested.is_set()
    with pytest.raises(KeyboardInterrupt), stop_on_signals():
        pytest.fail("the loop must not start")


def test_a_ctrl_c_while_modules_are_imported_waits_for_them(fresh):
    """Deferred (while compiled extensions initialise, where a KeyboardInterrupt can crash the
    interpreter), a SIGINT is only noted; `arm` raises it once the command's modules are in."""
    interrupts.install(defer=True)
    signal.raise_signal(signal.SIGINT)  # no KeyboardInterrupt here
    assert interrupts.requested.is_set()
    with pytest.raises(KeyboardInterrupt):
        interrupts.arm()
    with pytest.raises(KeyboardInterrupt):  # armed: a SIGINT raises at once
        signal.raise_signal(signal.SIGINT)


def test_a_second_ctrl_c_while_deferred_stops_at_once(fresh):
    interrupts.install(defer=True)
    signal.raise_signal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        signal.raise_signal(signal.SIGINT)


def test_a_deferred_ctrl_c_of_a_runs_set_up_stops_it_where_its_loop_starts(fresh):
    """comic train arms no earlier than its loop: a Ctrl-C of its set-up (compiling) raises
    there, and after the loop a Ctrl-C raises at once again."""
    interrupts.install(defer=True)
    with stop_on_signals():
        pass
    assert not interrupts.deferred()  # after the loop: armed
    interrupts.install(defer=True)
    signal.raise_signal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), stop_on_signals():
        pytest.fail("the loop must not start")


def test_a_run_with_no_ctrl_c_enters_its_loop(fresh):
    interrupts.install()
    with stop_on_signals() as stop:
        assert not stop.is_set()


def test_ctrl_c_in_a_command_without_a_stop_of_its_own_is_one_line(fresh, monkeypatch, capsys):
    from comic import cli

    def interrupted(argv):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_main", interrupted)
    with pytest.raises(SystemExit) as e:
        cli.main(["skills", "export", "RUN", "--command", "x"])
    assert e.value.code == 130
    assert capsys.readouterr().err == "interrupted\n"


class _CtrlCOnImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "comic.cli":
            raise KeyboardInterrupt


def test_ctrl_c_while_the_cli_is_imported_is_one_line(fresh, monkeypatch, capsys):
    monkeypatch.delitem(sys.modules, "comic.cli", raising=False)
    monkeypatch.setattr(sys, "meta_path", [_CtrlCOnImport(), *sys.meta_path])
    with pytest.raises(SystemExit) as e:
        entry.main()
    assert e.value.code == 130
    assert capsys.readouterr().err == "interrupted\n"
