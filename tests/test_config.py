"""TOML configuration: validation at load time, extends, --set overrides, and the TOML writer."""

from __future__ import annotations

import dataclasses
from typing import Literal

import pytest
import tomllib

from pipeline.config import bounded, build, parse_overrides, read_toml, to_mapping, to_toml
from pipeline.errors import InputError
from synthetic.scene import load_scene
from tests.conftest import SCENES, small_scene


@dataclasses.dataclass(frozen=True)
class Inner:
    rate: float = bounded(gt=0)
    size: tuple[int, int] = bounded(ge=1)
    mode: Literal["fast", "accurate"]


@dataclasses.dataclass(frozen=True)
class Outer:
    count: int = bounded(ge=0, le=10)
    on: bool
    inner: Inner


GOOD = {"count": 3, "on": True, "inner": {"rate": 2, "size": [4, 5], "mode": "fast"}}


def test_build_converts_types():
    config = build(Outer, GOOD, "x.toml")
    assert config == Outer(3, True, Inner(2.0, (4, 5), "fast"))
    assert isinstance(config.inner.rate, float)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"colour": 1}, "unknown key 'colour'"),
        ({"inner": {**GOOD["inner"], "speed": 1}}, "unknown key 'inner.speed'"),
        ({"count": 11}, "'count' must be at most 10"),
        ({"count": 2.5}, "'count' must be a whole number"),
        ({"on": 1}, "'on' must be true or false"),
        ({"inner": {**GOOD["inner"], "rate": 0}}, "'inner.rate' must be greater than 0"),
        ({"inner": {**GOOD["inner"], "rate": "1"}}, "'inner.rate' must be a number"),
        ({"inner": {**GOOD["inner"], "size": [4]}}, "'inner.size' must be a list of 2 values"),
        ({"inner": {**GOOD["inner"], "size": [0, 3]}}, "'inner.size' must be at least 1"),
        ({"inner": {**GOOD["inner"], "mode": "slow"}}, "'inner.mode' must be one of 'fast', 'accurate'"),
        ({"inner": 3}, "'inner' must be a table"),
    ],
)
def test_build_rejects_bad_values_naming_file_and_key(change, message):
    with pytest.raises(InputError) as caught:
        build(Outer, {**GOOD, **change}, "x.toml")
    assert str(caught.value).startswith("x.toml: ")
    assert message in str(caught.value)


def test_missing_key_is_named():
    data = dict(GOOD)
    del data["on"]
    with pytest.raises(InputError, match="missing key 'on'"):
        build(Outer, data, "x.toml")


def test_extends_merges_tables_key_by_key(tmp_path):
    (tmp_path / "base.toml").write_text("a = 1\n[t]\nx = 1\ny = 2\n")
    (tmp_path / "child.toml").write_text('extends = "base.toml"\n[t]\ny = 3\n')
    assert read_toml(tmp_path / "child.toml") == {"a": 1, "t": {"x": 1, "y": 3}}


def test_extends_loop_and_missing_file_are_errors(tmp_path):
    (tmp_path / "a.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(InputError, match="loop"):
        read_toml(tmp_path / "a.toml")
    with pytest.raises(InputError, match="no such file"):
        read_toml(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("a = = 1\n")
    with pytest.raises(InputError, match="not valid TOML"):
        read_toml(tmp_path / "bad.toml")


def test_parse_overrides_types_and_errors():
    assert parse_overrides(["a.b=1", "a.c=true", "d=[1, 2]", "e=word", "f='quoted'"]) == {
        "a": {"b": 1, "c": True},
        "d": [1, 2],
        "e": "word",
        "f": "quoted",
    }
    with pytest.raises(InputError, match="key=value"):
        parse_overrides(["novalue"])
    with pytest.raises(InputError, match="key=value"):
        parse_overrides(["a..b=1"])


def test_toml_writer_round_trips_a_scene():
    scene = small_scene("particles.phi=0.61", "effects.out_of_plane=true")
    text = scene.to_toml()
    assert tomllib.loads(text) == to_mapping(scene)
    assert to_toml({"s": 'a "q" \\ b', "n": {"x": [1.5, 2]}}) == 's = "a \\"q\\" \\\\ b"\n\n[n]\nx = [1.5, 2]\n'


def test_repository_scenes_load_with_the_papers_numbers():
    paper = load_scene(SCENES / "paper.toml", overrides=["particles.phi=0.8"])
    assert paper.n_particles == round(0.8 * (2 * 50.8 / 1.191) ** 2) == 5822
    assert paper.camera.window_mm == (15.0, 15.0) and paper.camera.fps == 840.0
    assert paper.plate_velocity_mm_s == pytest.approx(124.9, abs=0.1)  # Γ g / (2π f) at 50 Hz, Γ = 4
    for phi in (0.6, 0.8):
        assert 300 <= small_scene(f"particles.phi={phi}").n_particles <= 1500
