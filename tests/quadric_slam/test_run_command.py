"""run_command: the one place that turns what a command raises into exit statuses and one-line messages."""
from __future__ import annotations

import pytest

from quadric_slam.errors import InputError, run_command


def _raise(exc: BaseException):
    def body() -> int:
        raise exc
    return body


def test_returns_the_body_status_and_prints_nothing(capsys):
    assert run_command("prog", lambda: 0) == 0
    assert run_command("prog", lambda: 1) == 1
    assert capsys.readouterr().err == ""


def test_input_error_is_exit_2_with_one_line_naming_file_entry_field(capsys):
    bad = InputError("poses.json", "views[2]", "K", "not 3x3")
    code = run_command("prog", _raise(bad), error_prefix="prog: error: ")
    err = capsys.readouterr().err
    assert code == 2 and err == "prog: error: poses.json: views[2].K: not 3x3\n"


def test_ctrl_c_is_exit_130(capsys):
    assert run_command("prog", _raise(KeyboardInterrupt())) == 130
    assert capsys.readouterr().err == "prog: interrupted\n"


def test_listed_failures_are_exit_1_with_the_message(capsys):
    assert run_command("prog", _raise(RuntimeError("training diverged")), failures=(RuntimeError,)) == 1
    assert capsys.readouterr().err == "error: training diverged\n"


def test_anything_else_is_an_internal_error_in_one_line(capsys, monkeypatch):
    monkeypatch.delenv("ELLIPSE_RCNN_DEBUG", raising=False)
    assert run_command("prog", _raise(ZeroDivisionError("division by zero"))) == 1
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("prog: internal error: ZeroDivisionError: division by zero")


@pytest.mark.parametrize("exc", [SystemExit(3), GeneratorExit()])
def test_base_exceptions_other_than_ctrl_c_pass_through(exc):
    with pytest.raises(type(exc)):
        run_command("prog", _raise(exc))
