"""File I/O every side uses: atomic writes and one-line read errors that name the file."""

from __future__ import annotations

import json
import os
import re
import sys
import tempfile
from pathlib import Path

import yaml
from pydantic import BaseModel, ValidationError


def read_text(path: Path, error: type[Exception]) -> str:
    """The file's UTF-8 text; ``error`` with a one-line message naming the file otherwise."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: file is missing") from None
    except UnicodeDecodeError:
        raise error(f"{path}: corrupt JSON (not UTF-8 text)") from None
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror or exc})") from None


def as_created(tmp: str | Path) -> None:
    """Give a mkstemp file the permissions a plain open() would (0666 less the umask): mkstemp
    makes it 0600, and renamed into place it would be unreadable to everyone but its writer."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)


def write_text_atomic(path: Path, text: str) -> None:
    """Write via a temporary file in the same folder and rename, so a killed writer never
    leaves half a file and a reader never sees one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        as_created(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, data: dict | BaseModel, indent: int | None = None) -> None:
    if isinstance(data, BaseModel):
        text = data.model_dump_json(indent=indent)
    else:
        text = json.dumps(data, indent=indent)
    write_text_atomic(path, text + ("\n" if indent else ""))


def read_yaml_mapping(path: Path, what: str) -> dict:
    """A YAML file holding one mapping (settings); ValueError naming the file otherwise."""
    try:
        loaded = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"{path}: cannot read {what} ({str(exc).splitlines()[0]})") from None
    if not isinstance(loaded, dict):
        raise ValueError(f"{path}: expected a mapping of {what}, got {type(loaded).__name__}")
    return loaded


def one_line(text: object, limit: int = 200) -> str:
    """``text`` with every run of whitespace (newlines too) made one space, at most ``limit`` long:
    what an error line may quote of input it does not control (cut before the regex runs: a
    hostile value may be megabytes long)."""
    return re.sub(r"\s+", " ", str(text)[: 4 * limit]).strip()[:limit]


def first_error(exc: ValidationError) -> tuple[str, str, dict]:
    """A pydantic error's first problem: its dotted field path ("<root>" for the value as a
    whole), its message, and pydantic's error dict (type, loc, input) for callers that say more.
    The path and message are one line each: a field name can come from untrusted input."""
    err = exc.errors()[0]
    where = one_line(".".join(str(part) for part in err["loc"]), 80) or "<root>"
    return where, one_line(err["msg"].removeprefix("Value error, ")), err


def validation_message(exc: ValidationError, what: str, names: dict[str, str] | None = None) -> str:
    """One line for a pydantic error: ``what``, the first bad field (renamed through ``names``,
    e.g. to the command-line option that set it), what was wrong, and the value given."""
    field, msg, err = first_error(exc)
    loc = [str(part) for part in err["loc"]]
    if names and loc and loc[0] in names:
        field = ".".join([names[loc[0]], *loc[1:]])
    value = err.get("input")
    given = f" (got {value!r})" if err["type"] != "missing" and len(repr(value)) <= 40 else ""
    count = len(exc.errors())
    more = f" (+{count - 1} more)" if count > 1 else ""
    return f"{what}: {field}: {msg}{given}{more}" if loc else f"{what}: {msg}{more}"


def folder_problem(folder: Path) -> str | None:
    """Why ``folder`` could not be made or written, without making it; None when it can."""
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir():
        return f"{existing} is not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return None


def fail(message: str) -> int:
    """A command's one-line error on stderr; returns its exit code, 2."""
    print(f"error: {message}", file=sys.stderr)
    return 2
