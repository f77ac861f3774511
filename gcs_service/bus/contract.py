"""The Zenoh contract: one JSON Schema per ``ftc.*`` document, shipped with the package.

    from gcs_service.bus.contract import load_schema, validate
    validate(doc)                    # raises ValueError naming every violation

    python -m gcs_service.bus.contract validate < documents.jsonl   # e.g. `monitor --json`
    python -m gcs_service.bus.contract docs docs/zenoh.md            # re-render the tables

Invariants
----------
* The schemas (``gcs_service/bus/schemas/<kind>.v<N>.json``, JSON Schema 2020-12) are the one
  written statement of the documents; ``docs/zenoh.md`` renders them (its tables are generated
  from them, and a test holds the two equal).
* The schemas accept fields they do not declare (readers ignore unknown fields, and a
  compatible addition keeps the version); :func:`undeclared_fields` is the strict check that the
  service sends nothing undocumented.
* :func:`missing_units` holds the rule that ``units`` names a unit for every numeric field,
  except those a schema lists under ``x-no-units`` (identifiers, nested documents, matrices in
  the plant model's units).
* ``jsonschema`` is needed by :func:`validate` only (extra ``test``); the service never imports
  this module.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["SCHEMAS", "load_schema", "missing_units", "render_markdown", "undeclared_fields",
           "validate"]

SCHEMAS = ("ftc.alarm/1", "ftc.u_add/1", "ftc.residual/1", "ftc.status/1", "ftc.gains/1",
           "ftc.alarm_history/1", "ftc.operator/1", "ftc.output/1", "ftc.error/1",
           "ftc.u_applied/1", "ftc.fault/1")
"""Every document the service sends, by its ``schema`` value."""

_URN = "urn:ftc-gcs:schema:"
_BEGIN, _END = "<!-- schema {} (generated from gcs_service/bus/schemas) -->", "<!-- end schema -->"


def _file_name(schema_id: str) -> str:
    kind, _, version = schema_id.removeprefix("ftc.").partition("/")
    return f"{kind}.v{version}.json"


@cache
def _load(schema_id: str) -> str:
    if schema_id not in SCHEMAS:
        raise KeyError(f"unknown document schema {schema_id!r}, expected one of {SCHEMAS}")
    return (resources.files("gcs_service.bus") / "schemas" / _file_name(schema_id)).read_text(
        encoding="utf-8")


def load_schema(schema_id: str) -> dict[str, Any]:
    """The JSON Schema of ``schema_id`` (e.g. ``"ftc.alarm/1"``), a fresh copy."""
    return json.loads(_load(schema_id))  # type: ignore[no-any-return]


@cache
def _validator(schema_id: str) -> Any:
    try:
        import jsonschema
        from referencing import Registry, Resource
    except ImportError:  # pragma: no cover - jsonschema is in the test extra
        raise ImportError("validating documents needs jsonschema: pip install 'ftc-gcs[test]'"
                          ) from None
    registry = Registry().with_resources(
        (f"{_URN}{s}", Resource.from_contents(load_schema(s))) for s in SCHEMAS)
    cls = jsonschema.validators.validator_for(load_schema(schema_id))
    return cls(load_schema(schema_id), registry=registry,
               format_checker=cls.FORMAT_CHECKER)


def validate(doc: Any) -> None:
    """Check one document against the schema its ``schema`` field names.

    Raises
    ------
    TypeError
        Not an object.
    ValueError
        An unknown ``schema``, or every violation found, one per line.
    """
    if not isinstance(doc, Mapping):
        raise TypeError(f"a document is a JSON object, got {type(doc).__name__}")
    schema_id = doc.get("schema")
    if schema_id not in SCHEMAS:
        raise ValueError(f"unknown schema {schema_id!r}, expected one of {', '.join(SCHEMAS)}")
    errors = sorted(_validator(schema_id).iter_errors(doc), key=lambda e: list(e.path))
    if errors:
        lines = [f"{'/'.join(map(str, e.path)) or '<document>'}: {e.message}" for e in errors]
        raise ValueError(f"{schema_id} document of {doc.get('vehicle')!r} is invalid:\n  "
                         + "\n  ".join(lines))


def undeclared_fields(doc: Mapping[str, Any]) -> list[str]:
    """Top-level fields of ``doc`` its schema does not declare."""
    declared = load_schema(str(doc.get("schema")))["properties"]
    return sorted(k for k in doc if k not in declared)


def _numeric(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, int | float):
        return True
    if isinstance(value, Mapping):
        return any(_numeric(v) for v in value.values())
    if isinstance(value, list | tuple):
        return any(_numeric(v) for v in value)
    return False


def missing_units(doc: Mapping[str, Any]) -> list[str]:
    """Numeric fields of ``doc`` (numbers, or lists and objects holding numbers) that its
    ``units`` does not name, less the schema's ``x-no-units``."""
    exempt = set(load_schema(str(doc.get("schema"))).get("x-no-units", ()))
    units = doc.get("units") if isinstance(doc.get("units"), Mapping) else {}
    return sorted(k for k, v in doc.items()
                  if k not in exempt and k != "units" and _numeric(v) and k not in units)


# -- documentation ------------------------------------------------------------------------------

def _type_of(spec: Mapping[str, Any]) -> str:
    if "const" in spec:
        return f"`{json.dumps(spec['const'])}`"
    if "enum" in spec:
        return " \\| ".join(f"`{json.dumps(v)}`" for v in spec["enum"])
    if "$ref" in spec:
        return f"`{spec['$ref'].removeprefix(_URN)}`"
    if "oneOf" in spec:
        return " or ".join(_type_of(s) for s in spec["oneOf"])
    types = spec.get("type", "any")
    types = [types] if isinstance(types, str) else list(types)
    out = []
    for t in types:
        if t == "array" and "items" in spec:
            out.append(f"list of {_type_of(spec['items'])}")
        elif t == "object" and isinstance(spec.get("additionalProperties"), Mapping):
            out.append(f"object of {_type_of(spec['additionalProperties'])}")
        else:
            out.append(t)
    return " or ".join(out)


def render_markdown(schema_id: str) -> str:
    """The table of ``schema_id``'s fields as ``docs/zenoh.md`` shows it."""
    schema = load_schema(schema_id)
    required = set(schema.get("required", ()))
    no_units = set(schema.get("x-no-units", ()))
    lines = [f"`{schema_id}`: {schema['description']}", "",
             "| Field | Type | Always | Meaning |", "|---|---|---|---|"]
    for name, spec in schema["properties"].items():
        meaning = spec.get("description", "").replace("|", "\\|")
        if name in no_units:
            meaning += " (no unit)"
        lines.append(f"| `{name}` | {_type_of(spec)} | {'yes' if name in required else 'no'} "
                     f"| {meaning} |")
    return "\n".join(lines)


def render_docs(text: str) -> str:
    """``text`` (``docs/zenoh.md``) with every generated schema block rendered anew."""
    for schema_id in SCHEMAS:
        begin = _BEGIN.format(schema_id)
        start = text.find(begin)
        if start < 0:
            raise ValueError(f"no block {begin!r} in the document")
        end = text.find(_END, start)
        if end < 0:
            raise ValueError(f"block {begin!r} has no {_END!r}")
        text = f"{text[:start]}{begin}\n{render_markdown(schema_id)}\n{text[end:]}"
    return text


def main(argv: Sequence[str] | None = None) -> int:
    """``validate`` (JSON lines on stdin) or ``docs FILE`` (re-render the tables in FILE)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["docs"] and len(args) == 2:
        path = Path(args[1])
        path.write_text(render_docs(path.read_text(encoding="utf-8")), encoding="utf-8")
        return 0
    if args == ["validate"]:
        return _validate_lines(sys.stdin)
    print("usage: python -m gcs_service.bus.contract validate < FILE.jsonl | docs FILE.md",
          file=sys.stderr)
    return 2


def _validate_lines(lines: Iterable[str]) -> int:
    bad = 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            validate(json.loads(line))
        except (TypeError, ValueError) as exc:     # json.JSONDecodeError included
            bad += 1
            print(f"line {number}: {exc}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
