# flashsr developer entry points. Each target creates .venv on first use.
PYTHON ?= python3
TORCH  ?= torch==2.13.0
EXTRAS := export,viz,fast,sensors,downstream,ray,test
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# the newest release of every dependency (no constraints), in a venv of its own
LATEST := .venv-latest

.PHONY: demo test test-latest latest-venv venv clean bench constraints

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/flashsr demo --out runs/demo

test: $(STAMP)
	$(PY) -m pytest -q

# the suite against the newest releases (torch stays $(TORCH)): a release that breaks us shows the day it appears
latest-venv:
	test -x $(LATEST)/bin/python || $(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install -q --upgrade pip
	echo "$(TORCH)" > $(LATEST)/torch-constraint.txt
	$(LATEST)/bin/python -m pip install -q "$(TORCH)"
	$(LATEST)/bin/python -m pip install -q --upgrade --upgrade-strategy eager -c $(LATEST)/torch-constraint.txt \
		-e ".[$(EXTRAS)]"
	$(LATEST)/bin/python -m pip list --format=freeze | grep -i -E "^(hypothesis|numpy|scipy|rosbags|ouster-sdk|kiss-icp)=" || true

test-latest: latest-venv
	$(LATEST)/bin/python -m pytest -q -p no:cacheprovider

# rewrite constraints.txt from the tested .venv
constraints: $(STAMP)
	{ sed -n '1,3p' constraints.txt; $(PY) -m pip freeze --exclude-editable | grep -v -i -E "^(torch|nvidia|flashsr)"; } > constraints.txt.tmp
	mv constraints.txt.tmp constraints.txt

bench: $(STAMP)
	$(PY) benchmarks/bench_projection.py
	$(PY) benchmarks/bench_metrics.py
	$(PY) benchmarks/bench_simulate.py
	$(PY) benchmarks/bench_models.py
	$(PY) benchmarks/bench_train.py
	$(PY) benchmarks/bench_sim_realism.py
	$(PY) benchmarks/bench_pipeline.py
	$(PY) benchmarks/bench_edge_remedies.py
	$(PY) benchmarks/score_models.py flash_small flash_tiny
	$(VENV)/bin/flashsr benchmark --models flash,tulip --mc-samples 20 --threads 2

clean:
	rm -rf $(VENV) $(LATEST) runs .pytest_cache
