"""Apache Beam pipelines of the Kraken toolkit: `python -m pipelines.preprocess` (see pipelines/job.py)."""
