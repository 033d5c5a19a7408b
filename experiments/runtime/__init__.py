"""What the commands and the studies share (and the lab may import): the config and the objects
built from it, the gains files, figures and report text, errors and exit codes, output files,
provenance, the shared flags, and the session (``started``, ``prepare``, ``run_main``)."""

__all__ = ["config", "toml_writer", "build", "gains_io", "figures", "report", "errors", "files", "provenance", "flags", "session"]
