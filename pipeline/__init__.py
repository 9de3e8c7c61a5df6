"""grainpipe's analysis side: movie readers, detection, linking, structure metrics, the run-file store and the CLI.

The stages are one call each, importable from here (imported on first use, so that ``import pipeline`` stays quick):

* :func:`detect_movie` — every sphere of every frame of a movie, and what detection decided (D, method, notes);
* :func:`link_detections` — detections into trajectories;
* :func:`measure` — the paper's measures of a movie from its tracks (or its ground truth);
* :func:`run_movie` — all three on one movie, every table returned in memory;
* :func:`run_into` — all three on one movie streamed into a run file, in the same memory for any length;
* :func:`save` and :func:`open_run` — run files (each stage's result saved as its command saves it).

The package never imports :mod:`synthetic`; the two meet only at the run file's data contract.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("grainpipe")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

_API = {
    "detect_movie": "pipeline.detect",
    "Detections": "pipeline.detect",
    "DetectConfig": "pipeline.detect",
    "link_detections": "pipeline.link",
    "Tracks": "pipeline.link",
    "LinkConfig": "pipeline.link",
    "measure": "pipeline.metrics",
    "MovieResult": "pipeline.metrics",
    "MetricsConfig": "pipeline.metrics",
    "run_movie": "pipeline.chain",
    "run_into": "pipeline.chain",
    "MovieRun": "pipeline.chain",
    "open_run": "pipeline.store",
    "write_stage": "pipeline.store",
    "save": "pipeline.store",
    "open_movie": "pipeline.readers",
    "InputError": "pipeline.errors",
}
__all__ = sorted(_API)


def __getattr__(name: str):
    if name in _API:
        return getattr(import_module(_API[name]), name)
    raise AttributeError(f"module 'pipeline' has no attribute {name!r}")
