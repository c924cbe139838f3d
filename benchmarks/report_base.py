"""What the report's sections share: markdown tables, each figure's provenance line, and the
Report that reads the results and collects the sections."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path


def table(head: list[str], rows: list[list[object]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join("" if v is None else str(v) for v in row) + " |" for row in rows]
    return "\n".join(out)


def provenance(d: dict, command: str) -> str:
    m = d.get("machine", {})
    gpu = f", {m['gpu']}" if m.get("gpu") else ", no GPU"
    where = f"{m.get('cpu')}, {m.get('cores')} cores{gpu}"
    return f"`{command}` · commit {d.get('commit')} · {d.get('date')} · {where}"


class Report:
    """The results read once, the sections appended in order, the plots written beside."""

    def __init__(self, results: Path, out: Path) -> None:
        self.results, self.out = results, out
        self.figures = out.parent / "benchmarks"
        self.parts: list[str] = []

    def load(self, name: str) -> dict | None:
        path = self.results / f"{name}.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def figure(self, draw: Callable[..., Path], *args: object, name: str) -> str:
        path = draw(*args, self.figures / f"{name}.png")
        return f"![{name}]({path.relative_to(self.out.parent).as_posix()})"

    def section(self, title: str, name: str, command: str, body: Callable[[dict], list[str]]) -> None:
        d = self.load(name)
        self.parts.append(f"## {title}")
        if d is None:
            self.parts.append(f"Not measured yet: `{command}` writes `benchmarks/results/{name}.json`.")
            return
        self.parts += [provenance(d, command), *body(d)]
