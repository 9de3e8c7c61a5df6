"""The benchmark report: Pareto fronts, Markdown, files written, comparison with an earlier report; and the command
line's start-up, which must not import the stages' libraries."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from synthetic.report import Table, Tradeoff, compare, markdown, pareto_front, write_report


def test_pareto_front_keeps_the_points_nothing_beats() -> None:
    cost = np.array([1.0, 2.0, 3.0, 4.0, 2.5, np.nan])
    accuracy = np.array([5.0, 3.0, 3.5, 1.0, 2.0, 0.1])
    # (3, 3.5) is beaten by (2, 3) and (2.5, 2.0); the NaN cost is left out.
    assert pareto_front(cost, accuracy).tolist() == [0, 1, 4, 3]


def test_pareto_front_of_ties_keeps_the_first_of_equal_cost() -> None:
    assert pareto_front(np.array([1.0, 1.0, 2.0]), np.array([2.0, 1.0, 1.0])).tolist() == [1]


def _table(scale: float = 1.0) -> Table:
    data = pd.DataFrame(
        {
            "method": ["fast", "accurate", "slow | odd"],
            "ms per frame": [1.0 * scale, 10.0, 100.0],
            "σ/CRLB": [1.3, 1.0 * scale, np.nan],
        }
    )
    return Table("detect_demo", "A demo", data, note="A note.", tradeoff=Tradeoff("ms per frame", "σ/CRLB", "fast"))


def test_markdown_shows_every_row_and_escapes_pipes() -> None:
    text = markdown(_table())
    assert text.startswith("### A demo\n")
    assert "| method | ms per frame | σ/CRLB |" in text
    assert r"| slow \| odd | 100 | — |" in text
    assert "![A demo](detect_demo.png)" in text and text.rstrip().endswith("A note.")


def test_write_report_writes_the_markdown_a_csv_per_table_and_a_plot_per_tradeoff(tmp_path) -> None:
    plain = Table("plain", "Plain", pd.DataFrame({"what": ["a"], "value": [2.0]}))
    written = write_report(tmp_path, "Heading", [("detect", [_table()]), ("other", [plain])])
    assert sorted(path.name for path in written) == ["REPORT.md", "detect_demo.csv", "detect_demo.png", "plain.csv"]
    report = (tmp_path / "REPORT.md").read_text(encoding="utf-8")
    assert report.startswith("# Heading\n") and "## detect" in report and "## other" in report
    assert (tmp_path / "detect_demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    back = pd.read_csv(tmp_path / "detect_demo.csv")
    assert back["ms per frame"].tolist() == [1.0, 10.0, 100.0]


def test_compare_gives_each_figure_as_a_ratio_to_the_earlier_report(tmp_path) -> None:
    earlier, now = tmp_path / "earlier", tmp_path / "now"
    write_report(earlier, "before", [("detect", [_table()])])
    write_report(now, "after", [("detect", [_table(scale=0.5)])])
    lines = compare(now, earlier)
    assert "detect_demo / fast: ms per frame 0.5, σ/CRLB 1" in lines
    assert "detect_demo / accurate: ms per frame 1, σ/CRLB 0.5" in lines
    # A figure that is missing (NaN) on either side is not compared.
    assert not any(line.startswith("detect_demo / slow") and "σ/CRLB" in line for line in lines)


def test_bench_refuses_an_unknown_stage_in_one_line(tmp_path, capsys) -> None:
    assert main(["bench", "detection", "-o", str(tmp_path / "report")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "detection" in error and "chain" in error


def test_bench_refuses_to_compare_with_a_folder_without_a_report(tmp_path, capsys) -> None:
    assert main(["bench", "link", "-o", str(tmp_path / "report"), "--compare", str(tmp_path)]) == 2
    assert "REPORT.md" in capsys.readouterr().err


@pytest.mark.parametrize("arguments", [["--help"], ["detect", "--help"], ["bench", "--help"]])
def test_help_imports_no_stage_library(arguments) -> None:
    """Listing the commands and their options must not pay for SciPy, Numba, pymunk, pandas, OpenCV or h5py."""
    probe = (
        "import sys\n"
        "from pipeline.cli import main\n"
        "try:\n"
        f"    main({arguments!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        "heavy = ('scipy', 'numba', 'pymunk', 'pandas', 'cv2', 'h5py', 'matplotlib', 'dask')\n"
        "print(','.join(name for name in heavy if name in sys.modules), file=sys.stderr)\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert done.stderr.strip() == ""


def test_timed_command_reports_the_childs_own_peak_memory() -> None:
    """The child's peak, not the parent's carried across fork and exec (which ru_maxrss would give)."""
    from synthetic.bench import timed_command

    ballast = np.ones(60_000_000)  # 480 MB in this process, which the child must not inherit in its figure
    small = timed_command([sys.executable, "-c", "import time; time.sleep(0.2)"])[1]
    large = timed_command([sys.executable, "-c", "import numpy, time; a = numpy.ones(40_000_000); time.sleep(0.2)"])
    del ballast
    assert small < 100 and 300 < large[1] < 450 and large[0] > 0.2


def test_timed_command_names_a_failing_command_in_one_line() -> None:
    from pipeline.errors import InputError
    from synthetic.bench import timed_command

    with pytest.raises(InputError, match="boom"):
        timed_command([sys.executable, "-c", "import sys; print('first', file=sys.stderr); sys.exit('boom')"])
