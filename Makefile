# colmap_cd: `make demo` runs the pipeline on the sample street scene, `make test` runs the tests.
# Both bootstrap .venv through `make install`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SAMPLE := sample_reconstructions/street_small

.PHONY: install demo test benchmark clean-sample

install: $(STAMP)

$(STAMP): pyproject.toml
	@bash scripts/ensure-system-packages.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	@touch $(STAMP)

$(SAMPLE)/summary.json: $(STAMP)
	$(BIN)/colmap-cd synth $(SAMPLE) --size small --seed 0 --overwrite

demo: $(SAMPLE)/summary.json
	$(BIN)/colmap-cd init $(SAMPLE)/map
	$(BIN)/colmap-cd queries add $(SAMPLE)/map --images $(SAMPLE)/queries/images \
		--poses $(SAMPLE)/queries/poses.txt --intrinsics $(SAMPLE)/queries/intrinsics.txt --batch demo
	$(BIN)/colmap-cd pairs $(SAMPLE)/map
	$(BIN)/colmap-cd align $(SAMPLE)/map
	$(BIN)/colmap-cd detect $(SAMPLE)/map --semantics labels:$(SAMPLE)/gt/semantics
	$(BIN)/colmap-cd evaluate masks $(SAMPLE)/map --gt $(SAMPLE)/gt/change_masks
	$(BIN)/colmap-cd aggregate $(SAMPLE)/map
	$(BIN)/colmap-cd evaluate masks $(SAMPLE)/map --gt $(SAMPLE)/gt/change_masks --masks master --region full
	$(BIN)/colmap-cd describe $(SAMPLE)/map
	$(BIN)/colmap-cd propagate $(SAMPLE)/map
	$(BIN)/colmap-cd evaluate points $(SAMPLE)/map --gt $(SAMPLE)/gt/points3D_state.txt
	$(BIN)/colmap-cd changes $(SAMPLE)/map
	$(BIN)/colmap-cd export $(SAMPLE)/map $(SAMPLE)/map/filtered --overwrite
	$(BIN)/colmap-cd remap $(SAMPLE)/map --out $(SAMPLE)/map/merged --overwrite
	for m in sparse/0 filtered merged; do \
		$(BIN)/colmap-cd localize --model $(SAMPLE)/map/$$m --database $(SAMPLE)/map/database.db \
			--images $(SAMPLE)/localization/images --intrinsics $(SAMPLE)/localization/intrinsics.txt \
			--out $(SAMPLE)/localization/results_$$(echo $$m | tr / _).txt --quiet && \
		$(BIN)/colmap-cd evaluate localization --poses $(SAMPLE)/localization/results_$$(echo $$m | tr / _).txt \
			--gt $(SAMPLE)/localization/poses_true.txt || exit 1; \
	done
	$(BIN)/colmap-cd status $(SAMPLE)/map

test: $(STAMP)
	$(BIN)/python -m pytest -q

benchmark: $(STAMP)
	$(BIN)/python benchmarks/bench_pairs.py
	$(BIN)/python benchmarks/bench_homography.py
	$(BIN)/python benchmarks/align_sample.py
	$(BIN)/python benchmarks/detect_sample.py
	$(BIN)/python benchmarks/bench_torchscript.py
	$(BIN)/python benchmarks/propagate_sample.py
	$(BIN)/python benchmarks/bench_propagate.py
	$(BIN)/python benchmarks/map_update_sample.py

clean-sample:
	rm -rf $(SAMPLE)
