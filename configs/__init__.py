"""The configuration defaults shipped with grainpipe: stage parameters, scenes and sweeps (TOML)."""
