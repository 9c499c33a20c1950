"""What stands around the pipeline: run and watch, map releases, the report, evaluation, compare,
localisation, the synthetic street and the demo."""
