"""The format contract: versioned JSON Schema files, and the small Python that uses them.

``sample.v2.json`` states every per-object field (shape, dtype, unit, frame, angle
convention); ``manifest.v2.json`` the commit file; ``README.md`` the layout, the formulas
and the rules. The writer and the tests validate against these files, and the Parquet
(Arrow) schema is derived from the same file (``x-arrow`` annotations), so they cannot
drift apart. The version 1 files describe folders written before format version 2.
"""

from __future__ import annotations

import json
import re
from functools import lru_cache
from importlib import resources

import pyarrow as pa

SAMPLE_SCHEMA = "sample.v2.json"
MANIFEST_SCHEMA = "manifest.v3.json"
MANIFEST_SCHEMAS = {1: "manifest.v1.json", 2: "manifest.v2.json", 3: "manifest.v3.json"}
VERSION_SCHEMA = "version.v1.json"


@lru_cache(maxsize=None)
def load(name: str) -> dict:
    """A schema file of this package, parsed."""
    return json.loads(resources.files(__package__).joinpath(name).read_text())


_TYPES = {
    "object": dict, "array": list, "string": str, "boolean": bool, "null": type(None),
    "integer": int, "number": (int, float),
}


def _is(value, t: str) -> bool:
    if t in ("integer", "number") and isinstance(value, bool):
        return False
    return isinstance(value, _TYPES[t])


def errors(value, schema: dict, where: str = "$") -> list[str]:
    """Violations of ``schema`` by ``value`` (the JSON Schema subset these files use)."""
    out: list[str] = []
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        if not any(_is(value, t) for t in types):
            return [f"{where}: expected {'/'.join(types)}, got {type(value).__name__}"]
    if "const" in schema and value != schema["const"]:
        out.append(f"{where}: must be {schema['const']!r}, got {value!r}")
    if "enum" in schema and value not in schema["enum"]:
        out.append(f"{where}: {value!r} not in {schema['enum']}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"]:
            out.append(f"{where}: {value} < minimum {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            out.append(f"{where}: {value} > maximum {schema['maximum']}")
    if isinstance(value, str) and "pattern" in schema and not re.search(schema["pattern"], value):
        out.append(f"{where}: {value!r} does not match {schema['pattern']}")
    if isinstance(value, list):
        if "minItems" in schema and len(value) < schema["minItems"]:
            out.append(f"{where}: {len(value)} items < {schema['minItems']}")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            out.append(f"{where}: {len(value)} items > {schema['maxItems']}")
        if "items" in schema:
            for i, v in enumerate(value):
                out += errors(v, schema["items"], f"{where}[{i}]")
    if isinstance(value, dict):
        if "propertyNames" in schema:
            for k in value:
                out += errors(k, schema["propertyNames"], f"{where} key {k!r}")
        for k in schema.get("required", []):
            if k not in value:
                out.append(f"{where}: missing field {k!r}")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for k, v in value.items():
            if k in props:
                out += errors(v, props[k], f"{where}.{k}")
            elif extra is False:
                out.append(f"{where}: unexpected field {k!r}")
            elif isinstance(extra, dict):
                out += errors(v, extra, f"{where}.{k}")
    return out


def table_columns() -> tuple[str, ...]:
    """The table-only columns (``x-table-columns``): a row minus these is a sample."""
    return tuple(load(SAMPLE_SCHEMA)["x-table-columns"])


def sample_of_row(row: dict) -> dict:
    """The ``<key>.json`` document a table row stands for: no table-only columns, no nulls."""
    extra = table_columns()
    return {k: v for k, v in row.items() if k not in extra and v is not None}


def validate(value, name: str) -> None:
    """Raise ValueError listing every violation of schema file ``name``."""
    errs = errors(value, load(name))
    if errs:
        raise ValueError(f"does not conform to {name}: " + "; ".join(errs[:5]))


_ARROW = {
    "string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_(),
    "list<float64>": pa.list_(pa.float64()), "list<int64>": pa.list_(pa.int64()),
    "list<bool>": pa.list_(pa.bool_()), "list<string>": pa.list_(pa.string()),
}


@lru_cache(maxsize=None)
def arrow_schema() -> pa.Schema:
    """The Parquet table schema: every sample field (sorted, nullable), then the table-only
    columns (``shard``, ``members``, ``member_bytes``, ``member_crc32``), from ``x-arrow``."""
    doc = load(SAMPLE_SCHEMA)
    props, extra = doc["properties"], doc["x-table-columns"]
    fields = [pa.field(k, _ARROW[props[k]["x-arrow"]], nullable=True) for k in sorted(props)]
    fields += [pa.field(k, _ARROW[v["x-arrow"]], nullable=False) for k, v in extra.items()]
    return pa.schema(fields, metadata={"monobev.sample_schema": doc["$id"]})
