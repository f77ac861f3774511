"""The Zenoh contract's JSON Schemas: valid, shipped, rendered in docs/zenoh.md, and strict
enough to catch a renamed field or a missing unit."""

from __future__ import annotations

import fnmatch
import json
import re
import tomllib
from pathlib import Path

import jsonschema
import pytest

from gcs_service.bus.contract import (SCHEMAS, load_schema, missing_units, render_docs,
                                      undeclared_fields, validate)

ROOT = Path(__file__).resolve().parents[2]
SCHEMA_DIR = ROOT / "gcs_service" / "bus" / "schemas"
DOCS = ROOT / "docs" / "zenoh.md"


def test_every_schema_is_valid_json_schema_2020_12_and_names_its_document() -> None:
    for schema_id in SCHEMAS:
        schema = load_schema(schema_id)
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["title"] == schema_id
        assert schema["properties"]["schema"] == {**schema["properties"]["schema"],
                                                  "const": schema_id}
        assert {"schema", "vehicle", "units"} <= set(schema["required"])


def test_every_schema_file_is_listed_and_shipped_as_package_data() -> None:
    files = sorted(p.name for p in SCHEMA_DIR.glob("*.json"))
    assert files == sorted(f"{s[4:].split('/')[0]}.v{s.split('/')[1]}.json" for s in SCHEMAS)
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]["gcs_service"]
    for name in files:
        assert any(fnmatch.fnmatch(f"bus/schemas/{name}", g) for g in globs), name


def test_the_docs_render_the_schemas() -> None:
    text = DOCS.read_text(encoding="utf-8")
    assert render_docs(text) == text, \
        "docs/zenoh.md is stale: python -m gcs_service.bus.contract docs docs/zenoh.md"


def test_every_json_example_in_the_docs_is_a_valid_document() -> None:
    blocks = re.findall(r"```json\n(.*?)```", DOCS.read_text(encoding="utf-8"), re.DOTALL)
    docs = [json.loads(line) for block in blocks for line in block.splitlines() if line.strip()
            and line.startswith("{")]
    assert {d["schema"] for d in docs} == set(SCHEMAS)
    for doc in docs:
        validate(doc)
        assert missing_units(doc) == [] and undeclared_fields(doc) == [], doc["schema"]


STATUS = {"schema": "ftc.status/1", "vehicle": "uav1", "t_s": 1.0, "sys_id": 1,
          "link_up": True, "link_alarm": False, "fault_alarm": False, "samples": 250,
          "corrections": 250, "rejected": {"non_finite_or_range": 0, "out_of_order": 0},
          "resets": 1, "gaps_bridged": 0, "threshold": 5.6, "calibrated": True,
          "warming_up": False, "ftc_enabled": True, "gamma": [10.0, 10.0], "acknowledged": [],
          "uptime_s": 2.0, "mavlink_drops": {"accepted": 750, "crc": 0},
          "foreign_datagrams": 0, "incomplete_samples": 0, "non_finite_samples": 0,
          "signing": False, "gain_set": "synth",
          "zenoh": {"mode": "peer", "router_connected": False, "routers": 0, "peers": 1,
                    "service": "gcs"},
          "units": {"t_s": "s", "uptime_s": "s", "threshold": "1", "samples": "1",
                    "corrections": "1", "rejected": "1", "resets": "1", "gaps_bridged": "1",
                    "mavlink_drops": "1", "foreign_datagrams": "1", "incomplete_samples": "1",
                    "non_finite_samples": "1", "gamma": "1", "zenoh": "1"}}


def test_a_renamed_or_mistyped_field_is_named_in_the_error() -> None:
    validate(STATUS)
    renamed = {k: v for k, v in STATUS.items() if k != "link_up"} | {"link": "ok"}
    with pytest.raises(ValueError, match="'link_up' is a required property"):
        validate(renamed)
    assert undeclared_fields(renamed) == ["link"]
    with pytest.raises(ValueError, match=r"samples: -1 is less than the minimum of 0"):
        validate({**STATUS, "samples": -1})
    with pytest.raises(ValueError, match="unknown schema 'ftc.status/9'"):
        validate({**STATUS, "schema": "ftc.status/9"})


def test_a_numeric_field_without_a_unit_is_found() -> None:
    assert missing_units(STATUS) == []
    units = {k: v for k, v in STATUS["units"].items() if k not in ("resets", "gamma")}
    assert missing_units({**STATUS, "units": units}) == ["gamma", "resets"]
    alarm = {"schema": "ftc.alarm/1", "vehicle": "uav1", "seq": 3, "t_s": 1.0,
             "units": {"t_s": "s"}}
    assert missing_units(alarm) == []                       # seq is an identifier


def test_the_command_line_validates_json_lines(capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    import io

    from gcs_service.bus.contract import main

    monkeypatch.setattr("sys.stdin", io.StringIO(json.dumps(STATUS) + "\n\n{}\n"))
    assert main(["validate"]) == 1
    assert capsys.readouterr().err.startswith("line 3: unknown schema None")
    monkeypatch.setattr("sys.stdin", io.StringIO(json.dumps(STATUS) + "\n"))
    assert main(["validate"]) == 0
    assert main([]) == 2


def test_the_sample_and_fault_documents_keep_the_contract() -> None:
    """The builders the bus, the recording and the live view share
    (:mod:`gcs_service.bus.documents`): valid, every numeric field with a unit, nothing
    undeclared; non-finite values become null; e = r - y."""
    from ftc_common.mavlink.fault_state import FaultState
    from gcs_service.bus import documents as d

    y, r = [3.61, float("nan"), 0.031], [3.6, -0.4, 0.03]
    state = FaultState(46_000_000, (1.0485, 0.0, 0.0), (True, False, False), (2, 0, 5),
                       (45.0, -1.0, 30.0), (-1.0, -1.0, 40.0))
    docs = [d.output_doc("uav1", 1.0, y, r), d.error_doc("uav1", 1.0, y, r),
            d.u_applied_doc("uav1", 1.0, [0.1, 0.9], [-0.5, 0.0]),
            d.u_add_doc("uav1", 1.0, [-0.5, 0.0]),
            d.residual_doc("uav1", 1.0, [0.0, 0.1, 0.2], 3.0, threshold=40.0),
            d.residual_doc("uav1", 1.0, [0.0, 0.1, 0.2], float("inf")),
            d.fault_doc("uav1", state),
            d.alarm_doc("uav1", {"event": "raise", "kind": "fault", "t_s": 1.0,
                                 "statistic": 50.0, "threshold": 40.0, "channels": ["Vv"]}, 1)]
    for doc in docs:
        validate(doc)
        assert missing_units(doc) == [] and undeclared_fields(doc) == [], doc["schema"]
    assert docs[0]["y"][1] is None and docs[1]["values"][1] is None
    assert docs[1]["values"][0] == pytest.approx(3.6 - 3.61, rel=1e-12)
    assert docs[5]["statistic"] is None and "threshold" not in docs[5]
    fault = docs[6]
    assert fault["kind"] == ["sinusoid", "none", "parameter"] and fault["t_s"] == 46.0
    assert fault["t0_s"] == [45.0, None, 30.0] and fault["t1_s"] == [None, None, 40.0]
    with pytest.raises(ValueError, match="active"):
        validate({**fault, "active": [1, 0, 0]})
