"""A small markdown report builder: sections appended in order, written atomically."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from napas_gpt.io import atomic_write_text


@dataclass
class Report:
    out_dir: Path
    title: str = "napas_gpt report"
    parts: list[str] = field(default_factory=list)

    def section(self, heading: str, text: str = "") -> None:
        self.parts.append(f"## {heading}\n\n{text.strip()}\n")

    def text(self, text: str) -> None:
        self.parts.append(text.strip() + "\n")

    def figure(self, path: Path, caption: str) -> None:
        rel = Path(path).resolve().relative_to(Path(self.out_dir).resolve())
        self.parts.append(f"![{caption}]({rel.as_posix()})\n\n*{caption}*\n")

    def write(self, name: str = "report.md") -> Path:
        body = f"# {self.title}\n\n" + "\n".join(self.parts)
        return atomic_write_text(Path(self.out_dir) / name, body)
