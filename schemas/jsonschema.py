"""JSON Schema for non-Python clients, generated from the Structs (never edited by hand)."""

import json

import msgspec

from schemas.messages import MESSAGES


def schema_files() -> dict[str, str]:
    """file name -> JSON Schema text, one file per message."""
    return {
        f"{name}.schema.json": json.dumps(msgspec.json.schema(kind), indent=2, sort_keys=True) + "\n"
        for name, kind in MESSAGES.items()
    }
