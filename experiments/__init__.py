"""Runnable studies, configs, the ``hydrojax`` command line, benchmarks and figures."""
