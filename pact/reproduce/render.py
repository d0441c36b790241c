"""What every section of REPORT.md shares: the stored results it reads, number formatting, the
pending marker, and the cell-by-cell verdict tally under the interval rule of ``model.stats``.
Each experiment module renders its own section with these; ``report.py`` assembles the page."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from model.stats import CONTRADICTED, HOLDS, INCONCLUSIVE, Interval, paired_bootstrap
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


@dataclass(frozen=True)
class Cell:
    """One cell of a claim under the interval rule (``model.stats``).

    ``verdict``: holds | contradicted | inconclusive; ``interval``: False when a side had one
    number, not per-trajectory values (the paper's tables; results stored before they were
    kept), which the rule cannot call anything but inconclusive; ``points``: whether the two
    means, read without their noise, lie the claimed way (said beside the verdict, never as it).
    """

    verdict: str
    interval: bool
    points: bool


@dataclass(frozen=True)
class Side:
    """One setting's number for a metric, and its per-trajectory values where they were kept."""

    value: float | None
    items: list[float] | None = None


def side(result: dict[str, Any] | None, key: str) -> Side:
    """``key`` (ate_m, map_mse, action_mae_rad) of a stored result: its ``eval`` metrics (or
    ``value``) and, where kept, ``eval.per_trajectory``."""
    if not result:
        return Side(None)
    metrics = result.get("eval", {})
    value = metrics.get(key, result.get("value"))
    return Side(value, metrics.get("per_trajectory", {}).get(key))


def paired(a: Side, b: Side) -> Interval | None:
    """The interval of a - b over the items both sides kept (trajectories, deployments); None
    without at least two of them on each side."""
    if not (a.items and b.items and len(a.items) == len(b.items) >= 2):
        return None
    return paired_bootstrap(b.items, a.items)


def beats(a: Side | float | None, b: Side | float | None, higher_is_better: bool = False) -> Cell | None:
    """The claim "a beats b" for one cell (lower is better unless ``higher_is_better``); None
    while either side is missing. Plain numbers (the paper's) are sides without items."""
    a, b = (x if isinstance(x, Side) else Side(x) for x in (a, b))
    if a.value is None or b.value is None:
        return None
    points = a.value > b.value if higher_is_better else a.value < b.value
    if (interval := paired(a, b)) is None:
        return Cell(INCONCLUSIVE, False, points)
    return Cell(interval.verdict("higher" if higher_is_better else "lower"), True, points)


@dataclass
class Tally:
    """One claim tested cell by cell under the interval rule: "holds" only when every measured cell
    holds, "contradicted" only when every one is contradicted, otherwise "inconclusive", with
    the counts, the cells that had no interval, and which way the bare numbers point."""

    cells: list[Cell] = field(default_factory=list)
    pending: int = 0

    def add(self, cell: Cell | None) -> None:
        if cell is None:
            self.pending += 1
        else:
            self.cells.append(cell)

    def verdict(self) -> str:
        if not self.cells:
            return "pending" if self.pending else "not measured"
        n = len(self.cells)
        counts = {v: sum(c.verdict == v for c in self.cells) for v in (HOLDS, CONTRADICTED, INCONCLUSIVE)}
        word = next((v for v, k in counts.items() if k == n), INCONCLUSIVE)
        notes = [] if counts[word] == n else [f"{k} of {n} cells {v}" for v, k in counts.items() if k]
        if bare := sum(not c.interval for c in self.cells):
            ways = sum(c.points for c in self.cells if not c.interval)
            where = "no intervals: one number per cell" if bare == n else f"{bare} cells without an interval"
            notes.append(f"{where}; the claimed way in {ways} of {bare}")
        notes += [f"{self.pending} cells pending"] if self.pending else []
        return f"**{word}**" + (f" ({'; '.join(notes)})" if notes else "")


def cell_verdict(cell: Cell | None) -> str:
    """The verdict of a claim tested in one cell."""
    tally = Tally()
    tally.add(cell)
    return tally.verdict()


def one_run_verdict(points: bool) -> str:
    """The verdict of a claim read from one run per setting (a trend over depths, K, data sizes,
    prompts): no interval, so inconclusive, with the way the numbers point."""
    return cell_verdict(Cell(INCONCLUSIVE, False, points))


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
