# colmap_cd: `make demo` runs the pipeline on the sample street scene, `make test` runs the tests.
# Both bootstrap .venv through `make install`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SAMPLE := sample_reconstructions/street_small

.PHONY: install demo test check durations benchmark bench-tables clean-sample

install: $(STAMP)

$(STAMP): pyproject.toml
	@bash scripts/ensure-system-packages.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	@touch $(STAMP)

# The whole mission on the sample street (built on first use, reused after): one `run` of its
# query batch with export and re-mapping, metrics against its ground truth, localisation
# against the original, filtered and re-mapped maps, and the HTML report in $(SAMPLE)/report.
demo: $(STAMP)
	$(BIN)/colmap-cd demo $(SAMPLE)

# Every test, in two processes (pytest-xdist) that share the built street; the slowest 25
# durations at the end.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --durations=25

# The inner loop: the linter, the tests that are fast by tests/durations.json and one small
# end-to-end batch.
check: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 -m "not slow"

# Measure every test and shared fixture again (what marks tests slow): tests/durations.json.
durations: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --record-durations tests/durations.json

# Every benchmark (hours: city_scale and timeline_sample are the long ones); each writes its
# table to benchmarks/results/NAME.json, and bench-tables puts them into the READMEs.
benchmark: $(STAMP)
	$(BIN)/python benchmarks/bench_pairs.py
	$(BIN)/python benchmarks/bench_homography.py
	$(BIN)/python benchmarks/align_sample.py
	$(BIN)/python benchmarks/detect_sample.py
	$(BIN)/python benchmarks/bench_torchscript.py
	$(BIN)/python benchmarks/propagate_sample.py
	$(BIN)/python benchmarks/bench_propagate.py
	$(BIN)/python benchmarks/map_update_sample.py
	$(BIN)/python benchmarks/compare_tsunami.py
	$(BIN)/python benchmarks/report_sample.py
	$(BIN)/python benchmarks/distortion_sample.py
	$(BIN)/python benchmarks/hard_sample.py
	$(BIN)/python benchmarks/hard_sample.py --preset default
	$(BIN)/python benchmarks/detect_speed.py
	$(BIN)/python benchmarks/bench_felzenszwalb.py
	$(BIN)/python benchmarks/bench_matching.py
	$(BIN)/python benchmarks/executors.py
	$(BIN)/python benchmarks/new_cloud.py
	$(BIN)/python benchmarks/throughput.py --work $(SAMPLE)/throughput
	$(BIN)/python benchmarks/city_scale.py
	$(BIN)/python benchmarks/staging.py
	$(BIN)/python benchmarks/evidence_sample.py
	$(BIN)/python benchmarks/bench_evidence.py
	$(BIN)/python benchmarks/pairs_sample.py
	$(BIN)/python benchmarks/real_photos.py --work $(SAMPLE)/real_photos
	$(BIN)/python benchmarks/bench_localize.py $(SAMPLE)/real_photos/castle-P30 $(SAMPLE)/real_photos/fountain-P11
	$(BIN)/python benchmarks/compare_sets.py
	$(BIN)/python benchmarks/releases_sample.py --remap-last
	$(BIN)/python benchmarks/timeline_sample.py --work $(SAMPLE)/timeline
	$(BIN)/python benchmarks/timeline_sample.py --work $(SAMPLE)/timeline --seed 1
	$(MAKE) bench-tables

# benchmarks/README.md's current tables and the README's Results table from benchmarks/results/.
bench-tables: $(STAMP)
	$(BIN)/python scripts/bench_tables.py

clean-sample:
	rm -rf $(SAMPLE)
