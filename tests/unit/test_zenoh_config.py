"""The [zenoh] table of a TOML file, read once for the service and the monitor."""

from __future__ import annotations

from pathlib import Path

import pytest

from ftc_common.errors import ConfigError
from gcs_service.bus.zenoh_config import read_zenoh_table


def test_reads_the_zenoh_table_and_names_its_source(tmp_path: Path) -> None:
    f = tmp_path / "z.toml"
    f.write_text('[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7447"]\n[other]\nx = 1\n')
    table, source = read_zenoh_table(f)
    assert table == {"mode": "client", "connect": ["tcp/127.0.0.1:7447"]}
    assert source == str(f)
    assert read_zenoh_table(None) == ({}, "<command line>")
    g = tmp_path / "no_table.toml"
    g.write_text("[other]\nx = 1\n")
    assert read_zenoh_table(g) == ({}, str(g))


@pytest.mark.parametrize("body, needle", [("[zenoh\nmode = 1\n", "cannot read"),
                                          ('zenoh = "tcp"\n', "must be a table")])
def test_bad_files_are_one_line_naming_the_file(tmp_path: Path, body: str, needle: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(body)
    with pytest.raises(ConfigError, match=needle) as err:
        read_zenoh_table(f)
    assert str(f) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="cannot read"):
        read_zenoh_table(tmp_path / "missing.toml")


def test_the_service_admin_space_is_off_unless_asked_for() -> None:
    """A port-0 listener does not turn the admin space on; --zenoh-adminspace does."""
    import argparse

    from gcs_service.service.app import add_arguments, zenoh_config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    default = zenoh_config_from_args(parser.parse_args([]))
    assert default.listen == ("tcp/127.0.0.1:7447",) and default.adminspace is False
    port0 = zenoh_config_from_args(parser.parse_args(["--zenoh-listen", "tcp/127.0.0.1:0"]))
    assert port0.listen == ("tcp/127.0.0.1:0",) and port0.adminspace is False
    asked = zenoh_config_from_args(parser.parse_args(["--zenoh-listen", "tcp/127.0.0.1:0",
                                                      "--zenoh-adminspace"]))
    assert asked.adminspace is True
