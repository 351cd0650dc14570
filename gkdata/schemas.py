"""The JSON Schemas in ``schemas/`` (Draft 2020-12) and their validation with the ``jsonschema`` package.

Every keyword of Draft 2020-12 is checked (``validate``); a schema using one we have not used
before is checked too, not silently passed over. Arrays may be Python tuples as well as lists.
"""

from __future__ import annotations

import json
from functools import cache, lru_cache
from pathlib import Path
from typing import Any

__all__ = ["SCHEMA_DIR", "load_schema", "validate"]

#: the schemas, inside the package: ``gkdata/schema_files`` links to the repository's ``schemas/``
#: (a checkout, an editable install) and holds copies of its files in a wheel
SCHEMA_DIR = Path(__file__).parent / "schema_files"


@cache
def load_schema(name: str) -> dict[str, Any]:
    """The schema ``schemas/<name>.schema.json``."""
    path = SCHEMA_DIR / f"{name}.schema.json"
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: schema not found; expected {name!r} among the package's schemas in {SCHEMA_DIR}"
        )
    return json.loads(path.read_text())


@lru_cache(maxsize=1)
def _validator_class() -> Any:
    from jsonschema import Draft202012Validator, validators

    checker = Draft202012Validator.TYPE_CHECKER.redefine("array", lambda _, v: isinstance(v, (list, tuple)))
    return validators.extend(Draft202012Validator, type_checker=checker)


_VALIDATORS: dict[int, tuple[dict[str, Any], Any]] = {}


def _validator(schema: dict[str, Any]) -> Any:
    hit = _VALIDATORS.get(id(schema))
    if hit is None or hit[0] is not schema:
        cls = _validator_class()
        cls.check_schema(schema)
        hit = _VALIDATORS[id(schema)] = (schema, cls(schema))
    return hit[1]


def validate(doc: Any, schema: dict[str, Any]) -> list[str]:
    """Errors (``/json/pointer: message``) where ``doc`` breaks ``schema``; empty when it conforms.
    Raises ``jsonschema.SchemaError`` for a schema that is not valid Draft 2020-12."""
    errors = sorted(_validator(schema).iter_errors(doc), key=lambda e: [str(p) for p in e.absolute_path])
    return [f"/{'/'.join(str(p) for p in e.absolute_path)}: {e.message}" for e in errors]
