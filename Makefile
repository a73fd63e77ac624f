# flashsr developer entry points. Each target creates .venv on first use.
PYTHON ?= python3
TORCH  ?= torch==2.13.0
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test venv clean bench

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[export,viz,fast,sensors,test]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/flashsr demo --out runs/demo

test: $(STAMP)
	$(PY) -m pytest -q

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
	rm -rf $(VENV) runs .pytest_cache
