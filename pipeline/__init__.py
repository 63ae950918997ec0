"""rlpipe pipeline: config, artifact store, runner, CLI, stages, I/O and the simulator."""

__version__ = "0.1.0"
