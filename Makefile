# Two commands: `make test` and `make demo`. Both create the virtual environment on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
EXAMPLE ?= examples/orchard_scene
OUT ?= localize_out

.PHONY: install test demo clean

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

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
