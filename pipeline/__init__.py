"""grainpipe's analysis side: movie readers, detection, linking, structure metrics, the run-file store and the CLI.

The package never imports :mod:`synthetic`; the two meet only at the run file's data contract.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("grainpipe")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
