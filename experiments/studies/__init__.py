"""Studies: ``python -m experiments.studies.<name>`` scripts behind the numbers the docs quote."""
