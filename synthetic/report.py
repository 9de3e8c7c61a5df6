"""The benchmark report: tables of figures, written as ``REPORT.md``, one CSV per table and one PNG per trade-off.

A :class:`Table` is one measurement: a title that says what was measured and how, a DataFrame of figures (the first
column names each row), a note for what the figures alone do not say, and optionally a :class:`Tradeoff` to plot:
accuracy against cost, one point per row, with the Pareto front (the rows no other row beats on both) drawn and the
default marked. :func:`compare` reads an earlier report's CSVs and gives each figure's ratio to it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.store import atomic_file


@dataclass(frozen=True)
class Tradeoff:
    """What one table's plot shows: ``accuracy`` (lower is better) against ``cost`` (lower is better), each a column.

    ``default`` is the first column's value of the row the defaults choose; ``group`` splits the rows into series
    (each its own front), e.g. the movie a method ran on.
    """

    cost: str
    accuracy: str
    default: str | None = None
    group: str | None = None
    log_cost: bool = True
    log_accuracy: bool = False


@dataclass(frozen=True)
class Table:
    """One table of the report (module docstring); ``key`` names its CSV and PNG files."""

    key: str
    title: str
    data: pd.DataFrame
    note: str = ""
    tradeoff: Tradeoff | None = None
    formats: dict[str, str] = field(default_factory=dict)
    """Column → format spec for the Markdown table (``".3f"``); other numbers are shown with 4 significant digits."""


def pareto_front(cost: np.ndarray, accuracy: np.ndarray) -> np.ndarray:
    """Indices of the points that no other point beats on both cost and accuracy (lower is better for both), in
    increasing cost."""
    finite = np.flatnonzero(np.isfinite(cost) & np.isfinite(accuracy))
    order = finite[np.lexsort((accuracy[finite], cost[finite]))]
    front, best = [], math.inf
    for index in order:
        if accuracy[index] < best:
            front.append(index)
            best = accuracy[index]
    return np.array(front, dtype=int)


def _cell(value: object, spec: str | None) -> str:
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            return "—"
        return format(value, spec) if spec else f"{value:.4g}"
    return str(value)


def markdown(table: Table) -> str:
    """The table as a Markdown section: its title, the table and its note."""
    frame = table.data
    header = "| " + " | ".join(str(column).replace("|", r"\|") for column in frame.columns) + " |"
    lines = [f"### {table.title}", "", header, "|" + "---|" * len(frame.columns)]
    for row in frame.itertuples(index=False):
        cells = (_cell(value, table.formats.get(column)) for column, value in zip(frame.columns, row, strict=True))
        lines.append("| " + " | ".join(cell.replace("|", r"\|") for cell in cells) + " |")
    if table.tradeoff is not None:
        lines += ["", f"![{table.title}]({table.key}.png)"]
    if table.note:
        lines += ["", table.note]
    return "\n".join(lines) + "\n"


def plot_tradeoff(table: Table, path: Path) -> None:
    """Accuracy against cost, one point per row labelled by its first column, each group's Pareto front drawn and
    the default ringed (PNG at ``path``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = table.tradeoff
    assert spec is not None
    frame = table.data
    label_column = frame.columns[0]
    figure, axes = plt.subplots(figsize=(8.0, 5.0), dpi=110)
    groups = frame.groupby(spec.group, sort=False) if spec.group else [(None, frame)]
    for name, part in groups:
        cost = part[spec.cost].to_numpy(dtype=float)
        accuracy = part[spec.accuracy].to_numpy(dtype=float)
        points = axes.plot(cost, accuracy, "o", label=str(name) if name is not None else None)[0]
        front = pareto_front(cost, accuracy)
        if len(front) > 1:
            axes.plot(cost[front], accuracy[front], "-", color=points.get_color(), alpha=0.5)
        for x, y, text in zip(cost, accuracy, part[label_column], strict=True):
            if np.isfinite(x) and np.isfinite(y):
                axes.annotate(str(text), (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
        if spec.default is not None:
            chosen = part[label_column].astype(str) == spec.default
            axes.plot(cost[chosen], accuracy[chosen], "o", ms=13, mfc="none", mec="black", label=None)
    from matplotlib.ticker import NullFormatter

    if spec.log_cost:
        axes.set_xscale("log")
        axes.xaxis.set_minor_formatter(NullFormatter())  # the minor ticks' labels overlap over less than a decade
    if spec.log_accuracy:
        axes.set_yscale("log")
        axes.yaxis.set_minor_formatter(NullFormatter())
    axes.set_xlabel(spec.cost)
    axes.set_ylabel(spec.accuracy)
    axes.set_title(table.title if len(table.title) < 70 else table.title[:67] + "…", fontsize=9)
    if spec.group:
        axes.legend(fontsize=7)
    axes.grid(alpha=0.3)
    figure.tight_layout()
    with atomic_file(path) as temporary:
        figure.savefig(temporary, format="png")
    plt.close(figure)


def write_report(folder: Path, heading: str, sections: Sequence[tuple[str, Iterable[Table]]]) -> list[Path]:
    """``REPORT.md``, a CSV per table and a PNG per trade-off in ``folder``; ``sections`` are (heading, tables) in
    the report's order. Returns the files written."""
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    text = [f"# {heading}", ""]
    for section, tables in sections:
        text += [f"## {section}", ""]
        for table in tables:
            text.append(markdown(table))
            csv = folder / f"{table.key}.csv"
            with atomic_file(csv) as temporary:
                table.data.to_csv(temporary, index=False)
            written.append(csv)
            if table.tradeoff is not None:
                plot_tradeoff(table, folder / f"{table.key}.png")
                written.append(folder / f"{table.key}.png")
    report = folder / "REPORT.md"
    with atomic_file(report) as temporary:
        Path(temporary).write_text("\n".join(text), encoding="utf-8")
    written.append(report)
    return written


def compare(folder: Path, earlier: Path) -> list[str]:
    """Each figure of ``folder``'s CSVs as a ratio to the same figure (same table, same row label, same column) in
    ``earlier``'s; tables or rows only one report has are named as such."""
    lines = []
    for csv in sorted(folder.glob("*.csv")):
        before_csv = earlier / csv.name
        if not before_csv.is_file():
            lines.append(f"{csv.stem}: new")
            continue
        now, before = pd.read_csv(csv), pd.read_csv(before_csv)
        label = now.columns[0]
        if label not in before.columns:
            lines.append(f"{csv.stem}: its rows are labelled differently; not compared")
            continue
        now, before = now.drop_duplicates(label).set_index(label), before.drop_duplicates(label).set_index(label)
        for row in now.index:
            if row not in before.index:
                lines.append(f"{csv.stem} / {row}: new")
                continue
            ratios = []
            for column in now.columns:
                if column not in before.columns:
                    continue
                a, b = (
                    pd.to_numeric(now.at[row, column], errors="coerce"),
                    pd.to_numeric(before.at[row, column], errors="coerce"),
                )
                if np.isfinite(a) and np.isfinite(b) and b != 0:
                    ratios.append(f"{column} {a / b:.3g}")
            if ratios:
                lines.append(f"{csv.stem} / {row}: " + ", ".join(ratios))
    return lines
