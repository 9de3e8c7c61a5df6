"""grainpipe's synthetic side: scenes, the pymunk simulation of the driven layer, the camera model, validation and
benchmarks. It may use :mod:`pipeline` (the store, the metrics); the reverse never happens."""
