"""The one guard of every command: an expected error is one line naming the command and its exit
code; any other error propagates with its traceback."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from demewalk.common.config import ConfigError
from demewalk.common.errors import CliError
from demewalk.common.genome import GenomeError
from demewalk.master.archive import ArchiveError
from demewalk.master.cli_support import run_command
from demewalk.master.dashboard.server import DashboardError
from demewalk.master.dispatch import JobFailedError, SpotCheckMismatch
from demewalk.master.export import ControllerFileError, VizError
from demewalk.master.store import StoreError


def _raising(err: BaseException, command: str = "plot") -> argparse.Namespace:
    def handler(args: argparse.Namespace) -> int:
        raise err

    return argparse.Namespace(command=command, func=handler)


@pytest.mark.parametrize("kind", [StoreError, VizError, ArchiveError, ConfigError, GenomeError, DashboardError,
                                  ControllerFileError])
def test_every_expected_error_is_a_cli_error_of_one_line_and_exit_2(
    kind: type[CliError], capsys: pytest.CaptureFixture[str]
) -> None:
    assert issubclass(kind, CliError) and kind.exit_code == 2
    assert run_command(_raising(kind("no run named 'x'"))) == 2
    out = capsys.readouterr()
    assert out.out == ""
    assert out.err == "demewalk plot: no run named 'x'\n"


def test_the_exit_code_is_the_errors_own(capsys: pytest.CaptureFixture[str]) -> None:
    class Refused(CliError):
        exit_code = 3

    assert run_command(_raising(Refused("not now"), "verify")) == 3
    assert capsys.readouterr().err == "demewalk verify: not now\n"


def test_a_stopped_run_says_what_to_do_next(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_command(_raising(JobFailedError("main/3/7", ["worker died"]), "run")) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("demewalk run: job main/3/7 failed 1 times: worker died; the run stopped")
    assert line.endswith("run the same command to resume)")
    assert run_command(_raising(SpotCheckMismatch("main/3/7", "w1", "w2", "trials[0].total"), "master")) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("demewalk master: spot check of job main/3/7: workers w1 and w2")
    assert "(--on-mismatch stop)" in line


def test_a_missing_file_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_command(_raising(FileNotFoundError("file 'g.f32' does not exist"), "evaluate")) == 2
    assert capsys.readouterr().err == "demewalk evaluate: file 'g.f32' does not exist\n"


def test_any_other_error_propagates() -> None:
    with pytest.raises(KeyError, match="a bug"):
        run_command(_raising(KeyError("a bug")))
    with pytest.raises(ValueError, match="also a bug"):  # a ValueError that is not a CliError is no excuse
        run_command(_raising(ValueError("also a bug")))


def test_a_handler_that_succeeds_returns_its_code(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_command(argparse.Namespace(command="verify", func=lambda a: 1)) == 1
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("argv", [["status"], ["best", "--deme", "0", "--out", "b.npy"]])
def test_a_client_that_finds_no_master_says_where_it_looked(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from demewalk.common.zconf import free_port
    from demewalk.master.cli import main

    monkeypatch.chdir(tmp_path)
    where = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    assert main([*argv, "--connect", where]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"demewalk {argv[0]}: cannot reach {where} (") and "is a master or router" in line
    assert not (tmp_path / "b.npy").exists()
