"""The ``hydrojax`` command line and the lab around the library.

Packages:
    commands   one module per ``hydrojax`` command (``cli`` dispatches)
    runtime    what the commands share: config, build, gains files, figures, report text, errors,
               files, provenance, the shared flags and the session (set-up and error path)
    lab        the bench's child processes and the HLO introspection
    studies    the studies behind the numbers of the docs (``python -m experiments.studies.<name>``)
    results    docs/results.md regenerated from the commands' JSON (``python -m experiments.results``)
"""

__all__ = ["commands", "runtime", "lab", "studies", "results"]
