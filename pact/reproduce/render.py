"""What every section of REPORT.md shares: the stored results it reads, number formatting, the
pending marker, and the cell-by-cell verdict tally. Each experiment module renders its own
section with these; ``report.py`` assembles the page."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pact.reproduce import paper
from pact.reproduce.scale import Scale


@dataclass
class Results:
    """The stored results of one reproduction plus the scale they were made at."""

    records: dict[str, dict[str, Any]]
    manifest: dict[str, Any]
    scale: Scale
    figures: Path
    written: list[str] = field(default_factory=list)

    @property
    def paper(self) -> paper.PaperTables:
        """The paper's sub-tables for this reproduction's modality (MuSHR for lidar, Habitat for rgb)."""
        return paper.TABLES[self.scale.modality]

    @property
    def rgb(self) -> bool:
        return self.scale.modality == "rgb"

    def get(self, unit_id: str) -> dict[str, Any] | None:
        rec = self.records.get(unit_id)
        return rec["result"] if rec else None

    def missing(self, ids: list[str]) -> list[str]:
        return [i for i in ids if i not in self.records]

    def figure(self, name: str, draw: Callable[[Path], Path]) -> str:
        draw(self.figures / name)
        self.written.append(name)
        return f"![{name}]({name})"


def fmt(v: float | None, digits: int = 4) -> str:
    if v is None:
        return "—"
    return f"{v:.{digits}g}" if abs(v) < 1 else f"{v:.{max(1, digits - 1)}f}"


def pending(title: str, missing: list[str]) -> list[str]:
    head = ", ".join(f"`{m}`" for m in missing[:6]) + (" …" if len(missing) > 6 else "")
    return [f"## {title}", "", f"**Pending**: waiting for {len(missing)} experiment(s): {head}.", ""]


def verdict(holds: int, total: int) -> str:
    if total == 0:
        return "not measured"
    if holds == total:
        return "**holds**"
    return "**does not hold**" if holds == 0 else f"**holds in {holds} of {total} cells**"


@dataclass
class Tally:
    """One claim tested cell by cell: how many measured cells agree, how many are ties (within
    TIE of each other, which one seed cannot order), how many are still pending."""

    holds: int = 0
    total: int = 0
    ties: int = 0
    pending: int = 0
    tie_rule: str = "within 1%"  # how a tie is defined, for the verdict text (see TIE)

    def add(self, ok: bool | str | None) -> None:
        if ok is None:
            self.pending += 1
            return
        self.total += 1
        self.ties += ok == "tie"
        self.holds += ok is True

    def verdict(self) -> str:
        if self.total == 0 and self.pending:
            return "pending"
        notes = [f"{self.ties} of {self.total} {self.tie_rule}, a tie"] if self.ties else []
        notes += [f"{self.pending} cells pending"] if self.pending else []
        return verdict(self.holds, self.total) + (f" ({'; '.join(notes)})" if notes else "")


TIE = 0.01  # relative difference below which "a beats b" is not claimed either way


def lt(a: float | None, b: float | None, or_equal: bool = False) -> bool | str | None:
    """a < b (a <= b with ``or_equal``); within TIE of each other: "tie" (True with ``or_equal``:
    "at least as good" includes a tie); None while either is missing."""
    if a is None or b is None:
        return None
    if abs(a - b) <= TIE * max(abs(a), abs(b)):
        return True if or_equal else "tie"
    return a < b


def none_done(
    r: Results, ids: list[str], title: str, claim: str, verdicts: list[str], paper_says: str = "holds"
) -> list[str] | None:
    """The pending section (and a pending verdict) when none of ``ids`` has finished, else None."""
    missing = r.missing(ids)
    if len(missing) < len(ids):
        return None
    verdicts.append(f"| {claim} | pending | {paper_says} |")
    return pending(title, missing)


def model_text(res: dict[str, Any]) -> str:
    """Which default model a result used, as the prompting and attention sections cite it."""
    i = res.get("model_identity")
    if not i:
        return "the checked-in default model"
    return (
        f"the checked-in default model, weights sha256 {i['sha256']}…: {i['mode']} training, {i['steps']} steps on "
        f"`{i['data']}`; {fmt(i['closed_loop_m_mean'])} m per deployment vs {fmt(i['closed_loop_straight_m_mean'])} m "
        "driving straight by its own metrics"
    )
