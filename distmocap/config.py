"""Configuration files: TOML read with tomllib into frozen, validated pydantic models.

Every config model derives from `StrictModel`: unknown keys are errors (with a "did you mean"),
NaN and infinity are rejected, and values are never silently coerced from strings. Help for each
key lives on the field (``Field(description=...)``) so that documentation can be checked against
the code (tests/test_docs.py).

Errors become one-line `ConfigError` messages naming the file and the key path, e.g.
``configs/x.toml: scene.noise_px: Input should be greater than or equal to 0 (got -1)``.
"""

from __future__ import annotations

import difflib
import tomllib
from pathlib import Path
from typing import Annotated, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic_core import PydanticCustomError

from .errors import ConfigError

__all__ = ["StrictModel", "load_toml", "parse_model", "load_model", "invalid", "PositiveFloat",
           "PositiveInt", "Vec2", "Vec3"]

PositiveFloat = Annotated[float, Field(gt=0)]
PositiveInt = Annotated[int, Field(gt=0)]
Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


def invalid(message: str) -> PydanticCustomError:
    """A validation error whose message is shown as is (no "Value error, " prefix)."""
    return PydanticCustomError("invalid", message.replace("{", "(").replace("}", ")"))

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base of every config table: frozen, no unknown keys, no NaN/inf, no str->number coercion."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True,
                              validate_default=True)


def load_toml(path) -> dict:
    """Read a TOML file into a dict; a missing file or a syntax error is a one-line ConfigError."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc.reason})") from None


def _models_in(ann) -> list:
    """Pydantic models named by an annotation (through Optional, list, Union, Annotated)."""
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return [ann]
    found = []
    for arg in getattr(ann, "__args__", ()) or ():
        found.extend(_models_in(arg))
    return found


def _walk(model: type[BaseModel], loc: tuple):
    """Follow an error location through the models.

    Returns the key path as the user wrote it (union tags that pydantic inserts removed) and the
    model that holds the last key, or None where the walk leaves the models.
    """
    parts: list = []
    current: list = [model]
    for i, part in enumerate(loc):
        if isinstance(part, int):
            parts.append(part)
            continue
        holder = next((m for m in current if part in m.model_fields), None)
        if holder is None:
            tagged = [m for m in current if _tag_of(m) == part]
            if tagged:
                current = tagged  # a discriminated-union tag, not a key
                continue
            parts.append(part)
            return parts, (current[0] if len(current) == 1 else None)
        parts.append(part)
        if i < len(loc) - 1:
            current = _models_in(holder.model_fields[part].annotation)
            if not current:
                return parts + list(loc[i + 1:]), None
    return parts, (current[0] if len(current) == 1 else None)


def _tag_of(model: type[BaseModel]):
    field = model.model_fields.get("kind")
    args = getattr(field.annotation, "__args__", ()) if field is not None else ()
    return args[0] if len(args) == 1 else None


def _format_error(err: dict, model: type[BaseModel], prefix: str, extra_keys=()) -> str:
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
    parts, holder = _walk(model, loc)
    path = prefix + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in parts).lstrip(".")
    if err["type"] == "extra_forbidden":
        hint = ""
        if holder is not None and parts:
            names = list(holder.model_fields) + (list(extra_keys) if len(parts) == 1 else [])
            close = difflib.get_close_matches(str(parts[-1]), names, n=1)
            if close:
                hint = f" (did you mean {close[0]!r}?)"
        return f"unknown key {path!r}{hint}"
    got = err.get("input")
    shown = "" if isinstance(got, (dict, list)) else f" (got {got!r})"
    return f"{path}: {err['msg']}{shown}"


def parse_model(data: dict, model: type[M], *, source: str = "config", prefix: str = "",
                extra_keys=()) -> M:
    """Validate a dict against `model`; errors become one ConfigError naming `source` and the key.

    Parameters
    ----------
    data : dict, e.g. from `load_toml`
    model : StrictModel subclass
    source : str, what to name in the message (usually the file path)
    prefix : str, key path of `data` inside the file (e.g. "reconstruction.")
    extra_keys : names that are valid elsewhere in the same file (suggested for a misspelled
        top-level key)
    """
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        # an unknown key first: a typo in a required key also reports that key as missing
        errors.sort(key=lambda e: e["type"] != "extra_forbidden")
        first = _format_error(errors[0], model, prefix, extra_keys)
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise ConfigError(f"{source}: {first}{more}") from None


def load_model(path, model: type[M]) -> M:
    """Read a TOML file and validate it against `model` (see `parse_model`)."""
    return parse_model(load_toml(path), model, source=str(path))
