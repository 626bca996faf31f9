# Two commands: `make test` and `make demo`. Both create the virtual environment on first use.
# `make tables [PROFILE=cpu|paper]` reproduces the paper's tables (hours; see README).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
EXAMPLE ?= examples/orchard_scene
OUT ?= localize_out
PROFILE ?= cpu
TABLES := results/tables/$(PROFILE)
RUNS := runs/tables/$(PROFILE)

.PHONY: install test demo clean tables fddb

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $@

install: $(VENV)/.installed

test: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 --dist loadfile tests

demo: $(VENV)/.installed
	$(VENV)/bin/localize --views $(EXAMPLE) --poses $(EXAMPLE)/poses.json --gt $(EXAMPLE)/gt.json \
		--out $(OUT) --rrd $(OUT)/recording.rrd
	@echo "Report: $(OUT)/report.md   Recording: $(OUT)/recording.rrd (open with: rerun $(OUT)/recording.rrd)"

data/fruit/test/annotations.json: | $(VENV)/.installed
	$(PY) -m eval generate-fruit --out data/fruit --seed 0 --workers 2

data/soe/test/annotations.json: | $(VENV)/.installed
	$(PY) -m eval generate-soe --out data/soe --seed 0 --workers 2

data/soe_separated/test/annotations.json: | $(VENV)/.installed
	$(PY) -m eval generate-soe --layout separated --out data/soe_separated --train 3000 --test 300 --seed 0 --workers 2

# Every row of the SOF and SOE tables (training resumes where it stopped), the 3D table of the
# same-budget Ellipse R-CNN and Mask R-CNN+ (one detector pass each, as the paper), and the Fig. 7
# regression-strategy study.
tables: $(VENV)/.installed data/fruit/test/annotations.json data/soe/test/annotations.json \
		data/soe_separated/test/annotations.json
	$(PY) -m eval tables all --profile $(PROFILE) --dataset sof
	$(PY) scripts/eval_3d.py --weights $(RUNS)/sof/ellipse_rcnn/model.safetensors \
		--baseline-weights $(RUNS)/sof/mask_rcnn_plus/model.safetensors \
		--scenes data/fruit/scenes3d_3view --scenes10 data/fruit/scenes3d_10view --out $(TABLES)/sof/table_3d \
		--no-flip-tta
	$(PY) -m eval regression-study all --profile $(PROFILE)
	$(PY) -m eval tables all --profile $(PROFILE) --dataset soe
	$(MAKE) fddb PROFILE=$(PROFILE)

# Table FDDB: three rows x ten folds of cross-validation on the real faces in ../shared/data/real/fddb,
# in two queues of one thread each (folds 1-5 and 6-10; each resumes where it stopped), then the
# table and figure in results/tables/PROFILE/fddb/.
fddb: $(VENV)/.installed
	OMP_NUM_THREADS=1 $(PY) -m eval fddb-table train --profile $(PROFILE) --folds 1-5 & first=$$!; \
	OMP_NUM_THREADS=1 $(PY) -m eval fddb-table train --profile $(PROFILE) --folds 6-10; second=$$?; \
	wait $$first && test $$second -eq 0
	$(PY) -m eval fddb-table render --profile $(PROFILE)

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
