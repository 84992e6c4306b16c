"""The one guard of the results commands: expected errors become one line and exit 2, others propagate."""

from __future__ import annotations

import argparse

import pytest

from demewalk.master.archive import ArchiveError
from demewalk.master.cli_support import guarded
from demewalk.master.export import VizError
from demewalk.master.store import StoreError


def _raising(err: BaseException) -> argparse.Namespace:
    def handler(args: argparse.Namespace) -> int:
        raise err

    return argparse.Namespace(command="plot", func=guarded(handler))


@pytest.mark.parametrize("err", [StoreError("no run named 'x'"), VizError("no run named 'x'"),
                                 ArchiveError("no run named 'x'")])
def test_an_expected_error_is_one_line_on_stderr_and_exit_2(err: Exception, capsys: pytest.CaptureFixture[str]) -> None:
    args = _raising(err)
    assert args.func(args) == 2
    out = capsys.readouterr()
    assert out.out == ""
    assert out.err == "demewalk plot: no run named 'x'\n"


def test_any_other_error_propagates() -> None:
    args = _raising(KeyError("a bug"))
    with pytest.raises(KeyError, match="a bug"):
        args.func(args)


def test_a_handler_that_succeeds_returns_its_code(capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(command="verify", func=guarded(lambda a: 1))
    assert args.func(args) == 1
    assert capsys.readouterr().err == ""
