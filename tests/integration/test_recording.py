"""MCAP recordings of live runs: ``demo`` records each run, the file reads back with the
``mcap`` library, its channels and counts are those of the run, every document keeps its
schema, the demo's metrics and figure traces are recomputed from it alone, and ``export``
writes one CSV per channel.

A short demo (one gain set, 9 s: the f2 window from 8 s) through real processes in lockstep.
(The campaign scores recomputed from recordings are in ``test_campaign.py``.)
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from tolerance import assert_close

from ftc_common.mavlink.tlog import read_tlog
from gcs_service import cli
from gcs_service.bus.contract import missing_units, undeclared_fields, validate
from gcs_service.runs.live import read_vehicle_tlog
from gcs_service.viz.channels import schema_of
from gcs_service.viz.record import channel_counts, read_documents, read_metadata
from gcs_service.viz.replay import demo_metrics, read_run

ROOT = Path(__file__).resolve().parents[2]
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
VARIANTS = ("none", "gamma_1", "gamma_10")
DOC_TOPICS = {
    f"/vehicle1/{k}"
    for k in (
        "output",
        "error",
        "u_add",
        "u_applied",
        "residual",
        "alarm",
        "status",
        "fault",
    )
}


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "out"
    assert (
        cli.main(
            [
                "demo",
                "--gains",
                SYNTH,
                "--duration",
                "9",
                "--no-figures",
                "--cpus",
                "none",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    return out


def test_the_recording_holds_every_channel_and_message_of_the_run(demo: Path) -> None:
    run = demo / "runs" / "synth_gamma_10"
    counts = channel_counts(run / "run.mcap")
    assert set(counts) == DOC_TOPICS | {"/mavlink/rx", "/mavlink/tx"}
    t, _, _, _ = read_vehicle_tlog(run / "vehicle.tlog")
    for kind in ("output", "error", "u_add", "u_applied", "residual"):
        assert counts[f"/vehicle1/{kind}"] == len(t) == 9 * 250 + 1, kind
    # The raw frames are the service's tlog: a record per frame received, per datagram sent.
    assert counts["/mavlink/rx"] + counts["/mavlink/tx"] == sum(
        1 for _ in read_tlog(run / "service.tlog")
    )
    docs = read_documents(run / "run.mcap")
    logged = [
        json.loads(x) for x in (run / "alarms_service.jsonl").read_text().splitlines()
    ]
    assert [(a["event"], a["kind"], a["t_s"]) for a in docs["/vehicle1/alarm"]] == [
        (a["event"], a["kind"], a["t_s"])
        for a in logged
        if a["schema"] == "ftc.alarm/1"
    ]
    meta = read_metadata(run / "run.mcap")
    assert meta["gain_set"] == "synth" and json.loads(meta["gamma"]) == [10.0, 10.0]
    # Every document keeps the schema of its channel, with its units, nothing undeclared.
    import jsonschema

    for topic, items in docs.items():
        kind = topic.rsplit("/", 1)[1]
        check = jsonschema.Draft202012Validator(schema_of(kind))
        for doc in items[:: max(1, len(items) // 50)]:
            check.validate(doc)
            assert missing_units(doc) == [] and undeclared_fields(doc) == [], topic
        if kind != "status":  # a status without a bus has no zenoh block
            validate(items[0])
    times = [d["t_s"] for d in docs["/vehicle1/output"]]
    assert times == sorted(times) and times[0] == 0.0


def test_the_demo_metrics_and_traces_are_recomputed_from_the_recordings_alone(
    demo: Path,
) -> None:
    metrics = json.loads((demo / "metrics.json").read_text())["gain_sets"]["synth"]
    runs = {k: read_run(demo / "runs" / f"synth_{k}" / "run.mcap") for k in VARIANTS}
    again = demo_metrics(runs)
    # The windows are the faults the vehicle reported: f2 on [8, 9) s of the cut scenario.
    assert (
        [(w["name"], w["t0_s"], w["t1_s"]) for w in again["windows"]]
        == [(w["name"], w["t0_s"], w["t1_s"]) for w in metrics["windows"]]
        == [("f2", 8.0, 9.0)]
    )
    for mine, theirs in zip(again["windows"], metrics["windows"]):
        for k in VARIANTS:
            assert_close(mine["rms_error"][k], theirs["rms_error"][k], rel=1e-12)
    for field in ("rms_error_whole_run", "peak_abs_u_add"):
        for k in VARIANTS:
            assert_close(again[field][k], metrics[field][k], rel=1e-12)
    # The figures' inputs are the vehicle tlog's, value for value.
    for k in VARIANTS:
        t, y, _, ua = read_vehicle_tlog(demo / "runs" / f"synth_{k}" / "vehicle.tlog")
        np.testing.assert_array_equal(runs[k].t_s, t)
        np.testing.assert_array_equal(runs[k].y, y)
        np.testing.assert_array_equal(runs[k].u_add, np.vstack([ua[1:], ua[-1:]]))
    assert runs["gamma_10"].alarms[0]["kind"] == "fault"


def test_export_writes_one_csv_per_channel(
    demo: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = demo / "runs" / "synth_gamma_1"
    assert cli.main(["export", str(run), "--csv", str(tmp_path / "csv")]) == 0
    counts = channel_counts(run / "run.mcap")
    # The status channel exists only if the run outlasted the service's 1 s timer, which a
    # lockstep run on a fast host need not: every other channel is always there.
    assert {f"/vehicle1/{k}" for k in ("output", "error", "u_add", "u_applied", "residual",
                                       "fault")} | {"/mavlink/rx", "/mavlink/tx"} <= set(counts)
    assert f"wrote {len(counts)} CSV files" in capsys.readouterr().out
    files = {p.name: p for p in (tmp_path / "csv").glob("*.csv")}
    assert set(files) == {t.strip("/").replace("/", "_") + ".csv" for t in counts}
    for topic, n in counts.items():
        with files[topic.strip("/").replace("/", "_") + ".csv"].open() as fh:
            rows = list(csv.DictReader(fh))
        assert len(rows) == n, topic
    with files["vehicle1_output.csv"].open() as fh:
        first = next(csv.DictReader(fh))
    assert {"log_time_ns", "t_s", "y.Vh", "y.Vv", "y.theta", "r.Vh"} <= set(first)
    assert int(first["log_time_ns"]) == round(float(first["t_s"]) * 1e9)
    # A directory that is not a run is refused in one line.
    assert cli.main(["export", str(tmp_path), "--csv", str(tmp_path / "x")]) == 2
    assert "no recording there" in capsys.readouterr().err
