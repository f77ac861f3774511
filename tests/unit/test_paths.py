"""The configuration set and the paths written in files (ftc_common.paths): found through the
package, relative to the file that names them, never written into the installed package;
``gcs-service init`` and the output checks that run before any work."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest

from ftc_common import paths
from ftc_common.errors import ConfigError
from gcs_service import cli
from gcs_service.bus.zenoh_config import ZenohConfig, read_zenoh_table
from gcs_service.campaigns.spec import load_campaign
from support import CONFIG_DIR, ROOT, VTOL

SHIPPED = sorted(p.relative_to(CONFIG_DIR) for p in CONFIG_DIR.rglob("*")
                 if p.is_file() and p.suffix in cli.CONFIG_SUFFIXES)


def test_the_shipped_set_of_a_checkout_is_its_config_directory() -> None:
    assert paths.shipped_config_dir() == CONFIG_DIR
    assert paths.installed_package_dirs() == ()    # a checkout's config/ is the working copy
    assert paths.default_config() == str(VTOL)
    assert paths.default_gains() == [str(CONFIG_DIR / "gains" / n)
                                     for n in ("paper.toml", "synth.toml")]


def test_the_environment_names_another_configuration_directory(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(paths.CONFIG_DIR_ENV, str(tmp_path))
    assert paths.default_config() == str(tmp_path / "vtol.toml")
    assert paths.default_synth_gains() == str(tmp_path / "gains" / "synth.toml")
    paths.check_config_dir()
    monkeypatch.setenv(paths.CONFIG_DIR_ENV, str(tmp_path / "absent"))
    with pytest.raises(ConfigError, match="FTC_GCS_CONFIG_DIR=.*absent: not a directory"):
        paths.check_config_dir()


def test_the_shipped_campaigns_load_from_any_directory(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for name in ("smoke", "paper", "sweep", "montecarlo", "montecarlo_10k"):
        c = load_campaign(CONFIG_DIR / "campaigns" / f"{name}.toml")
        assert c.config_path == str(VTOL)
        assert c.gains_path == str(CONFIG_DIR / "gains" / "synth.toml")
    assert list(tmp_path.iterdir()) == []


def test_a_relative_campaign_path_reads_as_before_from_the_root(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Normalised: the same strings as when the paths were relative to the working directory,
    # so the fingerprint of campaigns already run (docs/results) is unchanged.
    monkeypatch.chdir(ROOT)
    c = load_campaign("config/campaigns/smoke.toml")
    assert (c.config_path, c.gains_path) == ("config/vtol.toml", "config/gains/synth.toml")


def test_a_campaign_without_paths_uses_the_configuration_set(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[campaign]\nname = "c"\n[[scenario]]\nname = "free"\n')
    c = load_campaign(f)
    assert (c.config_path, c.gains_path) == (paths.default_config(), paths.default_synth_gains())


def test_a_path_relative_to_the_working_directory_still_works_with_one_warning(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    f = tmp_path / "old" / "c.toml"
    f.parent.mkdir()
    f.write_text('[campaign]\nname = "c"\nconfig = "config/vtol.toml"\n'
                 'gains = "config/gains/synth.toml"\n[[scenario]]\nname = "free"\n')
    monkeypatch.chdir(ROOT)
    with caplog.at_level(logging.WARNING, logger="ftc_common.paths"):
        c = load_campaign(f)
    assert c.config_path == "config/vtol.toml"
    warnings = [r.getMessage() for r in caplog.records if r.name == "ftc_common.paths"]
    assert len(warnings) == 2 and all("\n" not in w for w in warnings)
    assert "key 'campaign.config'" in warnings[0] and "relative to the working directory" in warnings[0]
    # It says what to write instead: the path relative to the file.
    assert os.path.relpath(VTOL, f.parent) in warnings[0]


def test_a_path_in_a_file_prefers_the_file_s_directory(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "here").mkdir()
    (tmp_path / "here" / "x.pem").write_text("file's")
    (tmp_path / "x.pem").write_text("cwd's")
    monkeypatch.chdir(tmp_path)
    src = tmp_path / "here" / "f.toml"
    assert paths.resolve_in_file("x.pem", src, "k") == str(tmp_path / "here" / "x.pem")
    assert paths.resolve_in_file("/abs/x.pem", src, "k") == "/abs/x.pem"
    # Missing everywhere: named relative to the file, so the error says where it was looked for.
    assert paths.resolve_in_file("y.pem", src, "k") == str(tmp_path / "here" / "y.pem")


def test_init_writes_an_editable_copy_and_overwrites_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dest = tmp_path / "cfg"
    assert cli.main(["init", str(dest)]) == 0
    out = capsys.readouterr().out
    assert f"{paths.CONFIG_DIR_ENV}={dest.resolve()}" in out and "--config" in out
    copied = sorted(p.relative_to(dest) for p in dest.rglob("*") if p.is_file())
    assert copied == SHIPPED and Path("zenoh/client.toml") in copied
    assert Path("foxglove/ftc.json") in copied and Path("autopilots/ardupilot.toml") in copied
    for rel in SHIPPED:
        assert (dest / rel).read_bytes() == (CONFIG_DIR / rel).read_bytes()
    (dest / "vtol.toml").write_text("# edited\n")
    assert cli.main(["init", str(dest)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists" in err[0] and "--force" in err[0]
    assert (dest / "vtol.toml").read_text() == "# edited\n"      # bad input loses nothing
    assert cli.main(["init", str(dest), "--force"]) == 0
    assert (dest / "vtol.toml").read_bytes() == VTOL.read_bytes()
    capsys.readouterr()
    assert cli.main(["init", str(CONFIG_DIR), "--force"]) == 2      # not onto itself
    assert "is the configuration set itself" in capsys.readouterr().err


def test_the_copy_s_campaigns_and_zenoh_files_point_into_the_copy(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    dest = tmp_path / "cfg"
    assert cli.main(["init", str(dest)]) == 0
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    c = load_campaign(dest / "campaigns" / "smoke.toml")
    assert c.config_path == str(dest / "vtol.toml")
    assert c.gains_path == str(dest / "gains" / "synth.toml")
    # The Zenoh example names its certificates and password relative to itself.
    zdir = dest / "zenoh"
    for name in ("certs/ca.pem", "certs/gcs.pem", "certs/gcs.key", "gcs.password"):
        (zdir / name).parent.mkdir(exist_ok=True)
        (zdir / name).write_text("x\n")
    table, source = read_zenoh_table(zdir / "client.toml")
    zc = ZenohConfig.from_mapping(table, source=source)
    assert zc.tls_root_ca == str(zdir / "certs" / "ca.pem")
    assert zc.password_file == str(zdir / "gcs.password")
    assert list(elsewhere.iterdir()) == []


def test_nothing_is_written_into_the_installed_package(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    site = tmp_path / "site-packages"
    installed = site / "ftc_common"
    (installed / "config_data" / "gains").mkdir(parents=True)
    monkeypatch.setattr(paths, "installed_package_dirs", lambda: (installed.resolve(),))
    target = installed / "config_data" / "gains" / "mine.toml"
    with pytest.raises(ConfigError, match="inside the installed package.*gcs-service init DIR"):
        paths.refuse_installed(target, "--out")
    paths.refuse_installed(site / "elsewhere.toml", "--out")     # beside it is not inside
    # synth refuses before solving, calibrate --write before its runs.
    assert cli.main(["synth", "--out", str(target)]) == 2
    assert cli.main(["calibrate", "--gains", str(target), "--write"]) == 2
    assert cli.main(["init", str(installed / "copy")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all("gcs-service init DIR" in line for line in err)
    assert not target.exists() and not (installed / "copy").exists()


@pytest.mark.parametrize("kind", ["file", "dir"])
def test_output_checks(tmp_path: Path, kind: str) -> None:
    check = paths.check_output_file if kind == "file" else paths.check_output_dir
    regular = tmp_path / "regular"
    regular.write_text("")
    check(tmp_path / "new" / "deeper" / "x", "--out")          # created later: fine
    with pytest.raises(ConfigError, match=r"^--out .*regular/x: .*regular is not a directory$"):
        check(regular / "x", "--out")
    with pytest.raises(ConfigError, match="regular is not a directory"):
        check(regular / "a" / "b", "--out")
    if kind == "file":
        with pytest.raises(ConfigError, match="is a directory, expected a file"):
            check(tmp_path, "--out")
        check(regular, "--out")                                   # an existing file: replaced
    else:
        with pytest.raises(ConfigError, match="exists and is not a directory"):
            check(regular, "--out")
        check(tmp_path, "--out")


def test_a_campaign_is_found_by_its_name_in_the_configuration_set(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from gcs_service.campaigns.spec import locate

    monkeypatch.chdir(tmp_path)
    assert locate("smoke") == locate("smoke.toml") == CONFIG_DIR / "campaigns" / "smoke.toml"
    assert locate("sub/smoke") == Path("sub/smoke")          # a path is a path
    (tmp_path / "smoke").write_text("")
    assert locate("smoke") == Path("smoke")                  # and a file here comes first
