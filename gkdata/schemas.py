"""The JSON Schemas in ``schemas/`` and a small validator for the subset of JSON Schema they use.

Supported keywords: type, enum, const, properties, required, additionalProperties (bool or
schema), patternProperties, propertyNames (pattern), items, minItems, maxItems, minimum, maximum,
exclusiveMinimum, exclusiveMaximum, pattern, minLength, anyOf, $ref (local ``#/$defs/...``).
Written here so that validating our own files needs no extra dependency.
"""

from __future__ import annotations

import json
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

__all__ = ["SCHEMA_DIR", "load_schema", "validate"]

#: the repository's schemas/ folder (gkdata is installed editable, or run from a checkout)
SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"

_TYPES = {
    "object": dict,
    "array": (list, tuple),
    "string": str,
    "integer": int,
    "number": (int, float),
    "boolean": bool,
    "null": type(None),
}


@lru_cache(maxsize=None)
def load_schema(name: str) -> dict[str, Any]:
    """The schema ``schemas/<name>.schema.json``."""
    path = SCHEMA_DIR / f"{name}.schema.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: schema not found (is gkdata installed from a checkout with 'pip install -e'?)")
    return json.loads(path.read_text())


def _type_ok(value: Any, t: str) -> bool:
    if t in ("integer", "number") and isinstance(value, bool):
        return False
    if t == "integer" and isinstance(value, float):
        return value.is_integer()
    return isinstance(value, _TYPES[t])


def validate(doc: Any, schema: dict[str, Any], *, root: dict[str, Any] | None = None, path: str = "") -> list[str]:
    """Errors (``path: message``) where ``doc`` breaks ``schema``; empty when it conforms."""
    root = schema if root is None else root
    where = path or "/"
    if "$ref" in schema:
        ref = schema["$ref"]
        if not ref.startswith("#/"):
            raise ValueError(f"only local $ref supported, got {ref!r}")
        target: Any = root
        for part in ref[2:].split("/"):
            target = target[part]
        return validate(doc, target, root=root, path=path)
    errors: list[str] = []
    if "anyOf" in schema:
        if all(validate(doc, s, root=root, path=path) for s in schema["anyOf"]):
            errors.append(f"{where}: matches none of the allowed forms")
    t = schema.get("type")
    if t is not None:
        types = t if isinstance(t, list) else [t]
        if not any(_type_ok(doc, x) for x in types):
            return errors + [f"{where}: expected {' or '.join(types)}, got {type(doc).__name__} {str(doc)[:60]!r}"]
    if "enum" in schema and doc not in schema["enum"]:
        errors.append(f"{where}: {doc!r} is not one of {schema['enum']}")
    if "const" in schema and doc != schema["const"]:
        errors.append(f"{where}: expected {schema['const']!r}, got {doc!r}")
    if isinstance(doc, str):
        if "pattern" in schema and not re.search(schema["pattern"], doc):
            errors.append(f"{where}: {doc!r} does not match {schema['pattern']!r}")
        if len(doc) < schema.get("minLength", 0):
            errors.append(f"{where}: shorter than {schema['minLength']}")
    if isinstance(doc, (int, float)) and not isinstance(doc, bool):
        if "minimum" in schema and doc < schema["minimum"]:
            errors.append(f"{where}: {doc} < minimum {schema['minimum']}")
        if "maximum" in schema and doc > schema["maximum"]:
            errors.append(f"{where}: {doc} > maximum {schema['maximum']}")
        if "exclusiveMinimum" in schema and doc <= schema["exclusiveMinimum"]:
            errors.append(f"{where}: {doc} <= exclusive minimum {schema['exclusiveMinimum']}")
        if "exclusiveMaximum" in schema and doc >= schema["exclusiveMaximum"]:
            errors.append(f"{where}: {doc} >= exclusive maximum {schema['exclusiveMaximum']}")
    if isinstance(doc, (list, tuple)):
        if len(doc) < schema.get("minItems", 0):
            errors.append(f"{where}: fewer than {schema['minItems']} items")
        if "maxItems" in schema and len(doc) > schema["maxItems"]:
            errors.append(f"{where}: more than {schema['maxItems']} items")
        items = schema.get("items")
        if isinstance(items, dict):
            for i, v in enumerate(doc):
                errors += validate(v, items, root=root, path=f"{path}/{i}")
    if isinstance(doc, dict):
        props = schema.get("properties", {})
        for r in schema.get("required", []):
            if r not in doc:
                errors.append(f"{where}: missing required {r!r}")
        pats = schema.get("patternProperties", {})
        names = schema.get("propertyNames")
        addl = schema.get("additionalProperties", True)
        for k, v in doc.items():
            sub = f"{path}/{k}"
            if names and "pattern" in names and not re.search(names["pattern"], k):
                errors.append(f"{sub}: name does not match {names['pattern']!r}")
            matched = False
            if k in props:
                errors += validate(v, props[k], root=root, path=sub)
                matched = True
            for p, s in pats.items():
                if re.search(p, k):
                    errors += validate(v, s, root=root, path=sub)
                    matched = True
            if not matched:
                if addl is False:
                    errors.append(f"{sub}: unexpected entry")
                elif isinstance(addl, dict):
                    errors += validate(v, addl, root=root, path=sub)
    return errors
