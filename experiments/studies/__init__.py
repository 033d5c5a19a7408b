"""The studies: flat scripts behind the numbers of the docs, each run as
``python -m experiments.studies.<name>`` (its module doc says what it measures and writes)."""
