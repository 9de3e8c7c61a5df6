"""A whole φ sweep in one command: every movie through every stage on Dask, then the φ-curve (``grainpipe sweep``).

A sweep file (TOML) is either synthetic — a ``scene``, the ``phi`` values to simulate and the ``frames`` of each
movie: simulate → render (in memory) → detect → link → measure — or recorded — ``[[movie]]`` tables with a ``path``
and its ``phi``: detect → link → measure. Either may carry ``[detect]``, ``[link]`` and ``[metrics]`` tables over
those stages' defaults, and a synthetic one ``set``, a list of ``key=value`` changes to its scene.

Each movie is one Dask task with a stable key (its φ), run on a LocalCluster of processes by default or on an
existing cluster by address. A task writes its run file beside its final name and moves it into place when it is
complete, so a run file under ``DIR/runs/`` is either complete or absent: ``--resume`` skips the complete ones made by
the same task (the run file records the task's fingerprint), and a task whose worker dies mid-movie is rerun
elsewhere without duplicate or missing rows. A synthetic movie's truth is
measured too (``DIR/truth/``), so that the φ-curve from the video path stands beside the one from the truth. The
curve and its phase points go to ``DIR/results/``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.compiled import COMPILE_NOTE, first_compilation
from pipeline.config import read_toml
from pipeline.errors import InputError
from synthetic.scene import DENSEST_PACKING, scene_path

SWEEP_KEYS = {"scene", "phi", "frames", "seed", "set", "movie", "detect", "link", "metrics"}


@dataclass(frozen=True)
class MovieTask:
    """One movie of a sweep: its φ, and either a scene to simulate (with the changes ``set``) or a recorded path."""

    phi: float
    scene: str | None = None
    changes: tuple[str, ...] = ()
    path: str | None = None
    config: Mapping[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> str:
        """The task's stable key and its run file's name."""
        return f"phi_{self.phi:.4f}"

    @property
    def fingerprint(self) -> str:
        """A digest of everything the task's result depends on; its run file records it, and ``--resume`` keeps
        only a run file whose task had the same."""
        text = json.dumps([self.phi, self.scene, list(self.changes), self.path, self.config], sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


def read_sweep(path: str | os.PathLike[str]) -> list[MovieTask]:
    """The movies of a sweep file, checked before any work (module docstring).

    Raises
    ------
    InputError
        For an unknown key, a sweep that is neither synthetic nor recorded, a φ outside (0, π/(2√3)), the same φ
        twice, or a recorded movie that does not exist.
    """
    data = read_toml(path)
    unknown = sorted(set(data) - SWEEP_KEYS)
    if unknown:
        raise InputError(path, f"unknown key '{unknown[0]}' (known here: {', '.join(sorted(SWEEP_KEYS))})")
    config = {name: data[name] for name in ("detect", "link", "metrics") if name in data}
    if ("scene" in data) == ("movie" in data):
        raise InputError(
            path, "a sweep names either a scene (with phi and frames) or [[movie]] tables with path and phi"
        )
    if "scene" in data:
        phis = data.get("phi")
        if not isinstance(phis, list) or not phis:
            raise InputError(path, "'phi' must be a list of filling fractions")
        frames, seed = data.get("frames"), data.get("seed", 0)
        changes = [*data.get("set", []), *([f"run.frames={frames}"] if frames else []), f"seed={seed}"]
        if not scene_path(data["scene"]).is_file():
            raise InputError(path, f"scene '{data['scene']}' is neither a file nor a scene shipped with grainpipe")
        tasks = [
            MovieTask(_phi(value, path), scene=str(data["scene"]), changes=tuple(changes), config=config)
            for value in phis
        ]
    else:
        if not isinstance(data["movie"], list):
            raise InputError(path, "'movie' must be [[movie]] tables with path and phi")
        tasks = []
        for entry in data["movie"]:
            if not isinstance(entry, dict) or set(entry) != {"path", "phi"}:
                raise InputError(path, "each [[movie]] table holds exactly path and phi")
            movie = Path(entry["path"])
            movie = movie if movie.is_absolute() else Path(path).parent / movie
            if not movie.exists():
                raise InputError(path, f"movie {entry['path']} does not exist")
            tasks.append(MovieTask(_phi(entry["phi"], path), path=str(movie), config=config))
    phis = [task.phi for task in tasks]
    twice = sorted({phi for phi in phis if phis.count(phi) > 1})
    if twice:
        raise InputError(path, f"φ = {twice[0]:g} is given more than once")
    return sorted(tasks, key=lambda task: task.phi)


def _phi(value: Any, path: str | os.PathLike[str]) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < DENSEST_PACKING:
        raise InputError(path, f"φ = {value!r} is not a filling fraction in (0, π/(2√3) = {DENSEST_PACKING:.4f})")
    return float(value)


PROGRESS_TOPIC = "grainpipe-sweep-stage"
"""The Dask event topic on which a worker says which stage of which movie it starts."""
COMPILING = "compiling"
"""What a worker says on the topic, in place of a stage, when it starts compiling grainpipe's kernels: each process
of a fresh install compiles them once (:func:`pipeline.compiled.first_compilation`)."""


def run_task(
    task: MovieTask, folder: str, detect_workers: int, on_stage: Callable[[str, str], None] | None = None
) -> str:
    """One movie of a sweep into ``folder/runs/<key>.h5`` (and, synthetic, its truth's measures into
    ``folder/truth/<key>.h5``), each written beside its name and moved into place when complete; returns the
    run file's path. This is what a Dask worker runs; ``on_stage(key, stage)`` is called as each stage starts, and
    with :data:`COMPILING` when the process first compiles grainpipe's kernels."""
    with first_compilation(lambda: on_stage(task.key, COMPILING) if on_stage is not None else None):
        return _run_stages(task, folder, detect_workers, on_stage)


def _run_stages(task: MovieTask, folder: str, detect_workers: int, on_stage: Callable[[str, str], None] | None) -> str:
    """The stages of :func:`run_task`."""
    from pipeline.chain import run_movie, run_settings
    from pipeline.config import build
    from pipeline.metrics import MetricsConfig, measure
    from pipeline.readers import ArrayMovie
    from pipeline.store import save, write_stage

    runs, truths = Path(folder, "runs"), Path(folder, "truth")
    target = runs / f"{task.key}.h5"

    def say(stage: str) -> None:
        if on_stage is not None:
            on_stage(task.key, stage)

    if task.path is not None:
        recorded = run_movie(task.path, task.config, phi=task.phi, workers=detect_workers, on_stage=say)

        def measured(temporary: Path) -> None:
            recorded.save(temporary)
            _sign(temporary, task)

        _atomically(target, measured)
        return str(target)
    from synthetic.render import render_movie
    from synthetic.scene import load_scene
    from synthetic.simulate import simulate

    scene = load_scene(task.scene, overrides=[*task.changes, f"particles.phi={task.phi}"])
    say("simulate")
    simulation = simulate(scene)
    say("render")
    frames: list = []
    truth = render_movie(simulation.truth, scene, frames.append, with_crlb=False)
    movie = ArrayMovie(frames, fps=scene.camera.fps, name=task.key)
    result = run_movie(movie, task.config, phi=task.phi, workers=detect_workers, on_stage=say)
    attrs = {**simulation.attrs, "diameter_px": scene.diameter_px, "mm_per_px": scene.mm_per_px}

    def with_truth(temporary: Path) -> None:
        write_stage(temporary, "truth", {"truth": truth}, attrs=attrs, config_toml=scene.to_toml())
        result.save(temporary)
        _sign(temporary, task)

    _atomically(target, with_truth)
    say("truth")
    config = build(MetricsConfig, run_settings(task.config)["metrics"], source="metrics.toml")
    from_truth = measure(truth, scene.diameter_px, tuple(scene.camera.sensor_px), config, phi=task.phi)
    _atomically(truths / f"{task.key}.h5", lambda temporary: save(temporary, from_truth))
    return str(target)


def _tell_client(key: str, stage: str) -> None:
    """Say on the sweep's progress topic, from the worker running the movie, that its stage starts."""
    from distributed import get_worker

    get_worker().log_event(PROGRESS_TOPIC, (key, stage))


def _atomically(target: Path, write) -> None:
    """``write(temporary)`` into a file beside ``target``, moved onto it only once it is complete
    (:func:`pipeline.store.atomic_file`)."""
    from pipeline.store import atomic_file

    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(target) as temporary:
        write(temporary)


def _sign(path: Path, task: MovieTask) -> None:
    """Record the task's fingerprint in its (not yet published) run file."""
    import h5py

    with h5py.File(path, "a") as handle:
        handle.attrs["sweep_task"] = task.fingerprint


def complete(path: Path, task: MovieTask) -> bool:
    """Whether ``task``'s run file exists, holds its movie's measures, and was made by the same task."""
    from pipeline.store import open_run

    try:
        run = open_run(path) if path.is_file() else None
    except InputError:
        return False
    return run is not None and run.has_table("movie_metrics") and run.attrs.get("sweep_task") == task.fingerprint


def run_sweep(
    tasks: list[MovieTask], folder: Path, workers: int | None, scheduler: str | None, resume: bool, say=print
) -> tuple[list[Path], list[InputError]]:
    """Every task not already complete (with ``resume``) on Dask — in this process (``workers`` 0), a LocalCluster
    of ``workers`` processes (default one per core, at most one per movie), or the cluster at ``scheduler``. Returns
    the run files of those that are complete, in φ order, and the refusals of the others: a movie whose input is bad
    (one that shows no layer of spheres, :mod:`pipeline.detect.quality`) does not stop the rest."""
    pending = [task for task in tasks if not (resume and complete(folder / "runs" / f"{task.key}.h5", task))]
    if resume and len(pending) < len(tasks):
        say(f"resume: {len(tasks) - len(pending)} of {len(tasks)} movies are complete; running {len(pending)}")
    cores = os.cpu_count() or 1
    done = [0]

    compiling_said = [False]

    def stage_started(key: str, stage: str) -> None:
        if stage != COMPILING:
            say(f"{key}: {stage} ({done[0]}/{len(pending)} movies done)")
        elif not compiling_said[0]:  # every worker process compiles; the wait is said once
            compiling_said[0] = True
            say(f"{key}: {COMPILE_NOTE}")

    refused: dict[str, InputError] = {}

    def finished(key: str, error: InputError | None) -> None:
        done[0] += 1
        if error is None:
            say(f"{key}: done ({done[0]}/{len(pending)} movies done)")
        else:
            refused[key] = error
            say(f"{key}: refused ({done[0]}/{len(pending)} movies done): {error}")

    def complete_runs() -> tuple[list[Path], list[InputError]]:
        runs = [folder / "runs" / f"{task.key}.h5" for task in tasks if task.key not in refused]
        return runs, [refused[task.key] for task in tasks if task.key in refused]

    if workers == 0 or not pending:
        for task in pending:
            try:
                run_task(task, str(folder), cores, stage_started)
            except InputError as error:
                finished(task.key, error)
            else:
                finished(task.key, None)
        return complete_runs()
    from dask.distributed import Client, LocalCluster, as_completed

    processes = workers or max(1, min(cores, len(pending)))
    cluster = (
        None
        if scheduler
        else LocalCluster(
            n_workers=processes, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=50
        )
    )
    with Client(scheduler or cluster) as client:
        client.subscribe_topic(PROGRESS_TOPIC, lambda event: stage_started(*event[1]))
        threads = max(1, cores // max(1, len(client.scheduler_info()["workers"])))
        futures = [
            client.submit(run_task, task, str(folder), threads, _tell_client, key=task.key, pure=False)
            for task in pending
        ]
        for future in as_completed(futures):
            try:
                future.result()
            except InputError as error:
                finished(future.key, error)
            else:
                finished(future.key, None)
        client.unsubscribe_topic(PROGRESS_TOPIC)
    if cluster is not None:
        cluster.close()
    # A task whose worker was killed leaves its unfinished file beside the name it was to take; every task is done.
    for leftover in [*folder.glob("runs/.*.tmp"), *folder.glob("truth/.*.tmp")]:
        leftover.unlink(missing_ok=True)
    return complete_runs()


def sweep_file(text: str) -> Path:
    """A sweep file: the path, or the name of a sweep shipped with grainpipe (``quick``, ``paper``)."""
    from pipeline.config import defaults_folder

    path = Path(text)
    shipped = defaults_folder() / "sweeps" / (path.name if path.suffix else f"{path.name}.toml")
    return path if path.exists() or path.parent != Path(".") or not shipped.is_file() else shipped


def run_sweep_command(args: argparse.Namespace) -> int:
    """``grainpipe sweep`` (its arguments: :mod:`synthetic.commands`)."""
    from pipeline.curve import write_curve

    path = sweep_file(args.sweep)
    tasks = read_sweep(path)
    folder = Path(args.output)
    if folder.exists() and not folder.is_dir():
        raise InputError(folder, "is a file; give a folder for the sweep")
    if args.workers is not None and args.workers < 0:
        raise InputError("--workers", f"must be 0 or more, not {args.workers}")
    folder.mkdir(parents=True, exist_ok=True)
    if not os.access(folder, os.W_OK):
        raise InputError(folder, "cannot be written")
    say = (lambda text: None) if args.quiet else print
    runs, refused = run_sweep(tasks, folder, args.workers, args.scheduler, args.resume, say)
    if refused and len(runs) < 2:
        raise refused[0]
    curve, points = write_curve(runs, folder / "results", args.replicates)
    truths = [folder / "truth" / run.name for run in runs]
    if all(truth.is_file() for truth in truths):
        write_curve(truths, folder / "results" / "from_truth", args.replicates)
    say(f"φ-curve of {len(curve)} movies in {folder / 'results'}")
    for row in points.itertuples():
        say(f"  {row.point}: {row.phi:.3f} [{row.low:.3f}, {row.high:.3f}] (paper {row.paper})")
    if refused:
        others = f" and {len(refused) - 1} more movies" if len(refused) > 1 else ""
        raise InputError(
            refused[0].source,
            f"{refused[0].problem} — left out of the curve{others}; the curve of the other {len(runs)} is in "
            f"{folder / 'results'}",
        )
    return 0
