"""Conventions both console programs share: ``--version`` from the package metadata, help that
gives every option's default, and one verbosity style (``-v``/``-q``)."""

from __future__ import annotations

import argparse
import logging
from importlib import metadata
from pathlib import Path

import pytest

from ftc_common.cli_support import HelpFormatter, log_level
from gcs_service import cli as gcs_cli
from gcs_service.bus import monitor
from sim_vehicle import cli as sim_cli

_FLAGS = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._CountAction,
          argparse._HelpAction, argparse._VersionAction)


def _parsers() -> dict[str, argparse.ArgumentParser]:
    main = gcs_cli.build_parser()
    out = {"gcs-service": main, "sim-vehicle": sim_cli._build_parser()}
    sub = next(a for a in main._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        if name != "monitor":          # the monitor parses its own arguments
            out[f"gcs-service {name}"] = parser
    out["gcs-service monitor"] = monitor.build_parser()
    return out


@pytest.mark.parametrize("main, prog", [(gcs_cli.main, "gcs-service"),
                                        (sim_cli.main, "sim-vehicle")])
def test_version_comes_from_the_package_metadata(main: object, prog: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        main(["--version"])  # type: ignore[operator]
    assert done.value.code == 0
    assert capsys.readouterr().out.startswith(f"{prog} {metadata.version('ftc-gcs')} ")


def test_every_option_has_help_with_its_default() -> None:
    parsers = _parsers()
    assert {"gcs-service init", "gcs-service run", "gcs-service demo",
            "gcs-service campaign"} <= set(parsers)
    for name, parser in parsers.items():
        assert parser.formatter_class is HelpFormatter, name
        formatter = parser._get_formatter()
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction) or action.help == argparse.SUPPRESS:
                continue                   # a deprecated spelling, hidden from the help
            what = f"{name} {'/'.join(action.option_strings) or action.dest}"
            assert action.help, f"{what}: no help"
            if not action.option_strings or isinstance(action, _FLAGS) or action.required:
                continue
            text = formatter._expand_help(action)
            assert text.count("default") >= 1, f"{what}: the help does not give the default"
            assert text.count("(default") <= 1, f"{what}: the default is given twice"
    help_text = parsers["gcs-service run"].format_help()
    assert "(default: udpin://127.0.0.1:14540)" in help_text
    assert "(default: 500.0)" in help_text


@pytest.mark.parametrize("flags, level", [([], logging.WARNING), (["-v"], logging.INFO),
                                          (["-vv"], logging.DEBUG), (["-v", "-v", "-v"],
                                                                     logging.DEBUG),
                                          (["-q"], logging.ERROR), (["-qq"], logging.CRITICAL),
                                          (["--verbose", "--quiet"], logging.WARNING)])
def test_one_verbosity_style_on_both_programs(flags: list[str], level: int) -> None:
    gcs = gcs_cli.build_parser().parse_args([*flags, "init", "d"])
    assert log_level(gcs) == level
    sub = gcs_cli.build_parser().parse_args(["init", "d", *flags])   # after the command, too
    assert log_level(sub) == level
    _, sim_level = sim_cli.parse_args(flags)
    assert sim_level == logging.getLevelName(level)


def test_verbosity_before_and_after_the_command_adds_up() -> None:
    args = gcs_cli.build_parser().parse_args(["-v", "init", "d", "-v"])
    assert log_level(args) == logging.DEBUG


def test_the_vehicle_s_old_log_level_option_still_works_with_a_warning(
        tmp_path: Path, caplog: pytest.LogCaptureFixture,
        capsys: pytest.CaptureFixture[str]) -> None:
    _, level = sim_cli.parse_args(["--log-level", "DEBUG"])
    assert level == "DEBUG"
    with caplog.at_level(logging.WARNING):
        assert sim_cli.main(["--config", str(tmp_path / "absent.toml")]) == 2
        assert not caplog.records
        assert sim_cli.main(["--log-level", "INFO", "--config", str(tmp_path / "absent.toml")]) == 2
    assert [r.getMessage().split(";")[0] for r in caplog.records] == [
        "--log-level is deprecated and goes in the next release"]
    assert capsys.readouterr().err.count("absent.toml: file not found") == 2
