"""One line per bad field: pydantic validation errors as the command line prints them.

Every config, manifest and row file of the project is a pydantic model. Pydantic's own message
is several lines per field plus a banner and a documentation URL; :func:`field_errors` turns a
:class:`pydantic.ValidationError` into one line per bad field (dotted field path, the value given,
what is allowed), and :func:`describe` prefixes each with where the input came from.
"""

from __future__ import annotations

from typing import Any

import pydantic

_MAX_VALUE_CHARS = 60


def _value(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _MAX_VALUE_CHARS else text[: _MAX_VALUE_CHARS - 3] + "..."


def _model_at(
    model: type[pydantic.BaseModel] | None, loc: tuple
) -> type[pydantic.BaseModel] | None:
    """The sub-model that holds the field at ``loc`` (``None`` if it cannot be told)."""
    for part in loc[:-1]:
        if model is None or not isinstance(part, str) or part not in model.model_fields:
            return None
        annotation = model.model_fields[part].annotation
        candidates = [annotation, *getattr(annotation, "__args__", ())]
        model = next(
            (c for c in candidates if isinstance(c, type) and issubclass(c, pydantic.BaseModel)),
            None,
        )
    return model


def field_errors(
    exc: pydantic.ValidationError, model: type[pydantic.BaseModel] | None = None
) -> list[str]:
    """One line per error: ``field 'a.b' = VALUE: what is allowed``.

    With ``model`` (the validated class), an unknown field lists the fields allowed there.
    """
    lines = []
    for err in exc.errors(include_url=False):
        # A tagged union's tag (``kind=...``, e.g. which env config) is not a field the user set.
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("kind=")))
        field = ".".join(str(p) for p in loc) or "(whole input)"
        if err["type"] == "extra_forbidden":
            owner = _model_at(model, loc)
            allowed = "" if owner is None else f" (allowed here: {', '.join(owner.model_fields)})"
            lines.append(f"field {field!r}: unknown setting{allowed}")
            continue
        if err["type"] == "missing":
            lines.append(f"field {field!r}: required but missing")
            continue
        if err["type"] in ("model_type", "model_attributes_type", "dict_type"):
            lines.append(
                f"field {field!r} = {_value(err.get('input'))}: a group of settings, not one "
                f"value; set its fields one by one ({field}.NAME=VALUE)"
            )
            continue
        message = str(err["msg"]).removeprefix("Value error, ")
        if not loc:  # a check of the whole config names its own fields; its input says nothing
            lines.append(message)
            continue
        lines.append(f"field {field!r} = {_value(err.get('input'))}: {message}")
    return lines


def describe(
    exc: pydantic.ValidationError, where: str, model: type[pydantic.BaseModel] | None = None
) -> str:
    """``where: field ...`` for each bad field, one per line."""
    return "\n".join(f"{where}: {line}" for line in field_errors(exc, model))
