"""Defaults shared by the CLI and the stage functions (kept import-light: no torch here)."""

# The matcher `deepmvs depth` uses unless --method says otherwise. It is the DeepMVS network once
# the shipped lite weights beat classical matching on the dev data (docs/benchmarks.md).
DEFAULT_METHOD = "classical"
