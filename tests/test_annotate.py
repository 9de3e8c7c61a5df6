"""``grainpipe annotate``: what was found, drawn on the frames it was found in."""

from __future__ import annotations

import cv2
import pytest

from pipeline.annotate import DETECTION_COLOUR, PALETTE
from pipeline.cli import main
from pipeline.store import open_run


@pytest.fixture(scope="module")
def linked(movie, tmp_path_factory):
    folder = tmp_path_factory.mktemp("annotate")
    detected, tracked = folder / "detected.h5", folder / "tracked.h5"
    assert main(["detect", str(movie[1]), "-o", str(detected), "--frames", "0:4", "--quiet"]) == 0
    assert main(["detect", str(movie[1]), "-o", str(tracked), "--frames", "0:4", "--quiet"]) == 0
    assert main(["link", str(tracked), "--quiet"]) == 0
    return movie[1], detected, tracked


def test_a_png_shows_each_sphere_centre_in_its_colour(linked, tmp_path):
    avi, detected, tracked = linked
    for run, table in ((detected, "detections"), (tracked, "tracks")):
        target = tmp_path / f"{table}.png"
        assert main(["annotate", str(avi), str(run), "-o", str(target), "--frames", "2:3", "--quiet"]) == 0
        image = cv2.imread(str(target))
        assert image.shape == (512, 512, 3)
        rows = open_run(run).table(table)
        rows = rows[(rows.frame == 2) & (rows.x > 3) & (rows.x < 508) & (rows.y > 3) & (rows.y < 508)]
        for _, row in rows.head(20).iterrows():
            rgb = DETECTION_COLOUR if table == "detections" else PALETTE[int(row.particle) % len(PALETTE)]
            assert tuple(image[round(row.y), round(row.x)]) == rgb[::-1]


def test_a_video_holds_every_frame_the_run_detected(linked, tmp_path):
    avi, _, tracked = linked
    for suffix in (".avi", ".mp4"):
        target = tmp_path / f"tracks{suffix}"
        assert main(["annotate", str(avi), str(tracked), "-o", str(target), "--quiet"]) == 0
        capture = cv2.VideoCapture(str(target))
        count = 0
        while capture.read()[0]:
            count += 1
        capture.release()
        assert count == 4
    assert not [path for path in tmp_path.iterdir() if path.name.startswith(".")]


def test_an_unknown_target_is_refused_in_one_line(linked, tmp_path, capsys):
    avi, detected, _ = linked
    target = tmp_path / "out.gif"
    assert main(["annotate", str(avi), str(detected), "-o", str(target)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "out.gif" in lines[0] and not target.exists()
