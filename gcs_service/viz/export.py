"""``gcs-service export RUN --csv DIR``: one CSV file per channel of a recording, for
PlotJuggler and spreadsheets.

Columns: ``log_time_ns``, then the document's fields flattened: a number or a boolean (as 0/1)
is one column; a list one column per element, named after the channel it holds
(``y.Vh``, ``values.delta_c``) or by index; an object one column per key (``rejected.out_of_order``).
Text fields (``schema``, ``vehicle``, ``event``, ...) are kept as they are; ``units`` and the
channel lists are not repeated on every row. The raw MAVLink topics become
``log_time_ns, sys_id, comp_id, msg_id, length, hex``.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ftc_common.errors import ConfigError
from ftc_common.paths import check_output_dir
from gcs_service.viz.record import iter_messages

_SKIP = ("units", "channels", "slots")


def flatten(doc: dict[str, Any]) -> dict[str, Any]:
    names = doc.get("channels") or doc.get("slots")
    row: dict[str, Any] = {}

    def put(key: str, value: Any) -> None:
        if isinstance(value, bool):
            row[key] = int(value)
        elif isinstance(value, dict):
            for k, v in value.items():
                put(f"{key}.{k}", v)
        elif isinstance(value, list):
            labels = names if names and len(names) == len(value) else range(len(value))
            for label, v in zip(labels, value):
                put(f"{key}.{label}", v)
        else:
            row[key] = "" if value is None else value

    for key, value in doc.items():
        if key not in _SKIP:
            put(key, value)
    return row


def _file_name(topic: str) -> str:
    return topic.strip("/").replace("/", "_") + ".csv"


def recording_of(run: str | Path) -> Path:
    """The MCAP file of ``run``: the file itself, or ``run.mcap`` in a run directory."""
    path = Path(run)
    if path.is_dir():
        path = path / "run.mcap"
    if not path.is_file():
        raise ConfigError(
            f"export {run}: no recording there (expected an .mcap file or a run "
            "directory holding run.mcap)"
        )
    return path


def export_csv(run: str | Path, out: str | Path) -> dict[str, int]:
    """Write one CSV per topic of the recording ``run`` into ``out``; rows per file."""
    path = recording_of(run)
    check_output_dir(out, "--csv")
    rows: dict[str, list[dict[str, Any]]] = {}
    for topic, encoding, t_ns, data in iter_messages(path):
        if encoding == "json":
            row = {"log_time_ns": t_ns, **flatten(json.loads(data))}
        else:
            row = {
                "log_time_ns": t_ns,
                "sys_id": data[5] if len(data) > 5 else "",
                "comp_id": data[6] if len(data) > 6 else "",
                "msg_id": int.from_bytes(data[7:10], "little") if len(data) > 9 else "",
                "length": len(data),
                "hex": data.hex(),
            }
        rows.setdefault(topic, []).append(row)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    for topic, table in rows.items():
        name = _file_name(topic)
        _write(out_dir / name, table)
        written[name] = len(table)
    return written


def _write(path: Path, table: Iterable[dict[str, Any]]) -> None:
    table = list(table)
    columns: dict[str, None] = {}
    for row in table:
        columns.update(dict.fromkeys(row))
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns), restval="")
        writer.writeheader()
        writer.writerows(table)
