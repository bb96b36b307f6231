# Two commands for a fresh machine: `make run` and `make test` (both create .venv when missing).
PYTHON ?= python3
VENV ?= .venv
# torch must come from this pin first: on these machines it is a local CPU build, while an unpinned
# torch (pulled in by a dependency) would download a multi-GB CUDA build. Override on other machines.
TORCH_SPEC ?= torch==2.13.0
EXTRAS ?= test,bench,scale,video,tensorboard,offline,onnx
# d3rlpy (benchmarks/offline_bc.py) pins gymnasium==1.0.0, which would replace ours; it runs on ours, so it
# is installed without its dependencies, which the bench extra lists.
D3RLPY_SPEC ?= d3rlpy==2.8.1
PY := $(VENV)/bin/python
comma := ,
STAMP := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))

.PHONY: run test test-slow install compile bench lint docs clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[$(EXTRAS)]"
	$(if $(findstring bench,$(EXTRAS)),$(PY) -m pip install --quiet --no-deps "$(D3RLPY_SPEC)")
	$(MAKE) --no-print-directory compile
	touch $@

install: $(STAMP)

# numba compiles each kernel on its first call and caches it beside its source (__pycache__). A tiny
# reproduction (past learning_starts, batches of 64+ envs: the paths `make run` takes) compiles them
# once at install, so the first `make run` and every test worker find them compiled (about 36 s here).
compile:
	@echo "compiling the simulator's and learner's kernels ahead (numba cache)"
	@tmp=$$(mktemp -d) && $(PY) cli.py reproduce --scale quick --episodes 8 --collect-episodes 70 \
		--eval-episodes 70 --out $$tmp/warm --no-progress > $$tmp/log 2>&1 \
		|| { cat $$tmp/log; rm -rf $$tmp; exit 1; }; rm -rf $$tmp

run: $(STAMP)
	$(PY) cli.py reproduce --scale quick --out runs/repro-quick

# pytest-xdist runs the tests on one worker per core; tests/conftest.py pins each worker's threads.
test: $(STAMP)
	$(PY) -m pytest -n auto

# The fault suite (crash points, tampering, concurrent publishers, bad input) and other long checks.
test-slow: $(STAMP)
	$(PY) -m pytest -n auto -m slow


bench: $(STAMP)
	$(PY) benchmarks/bench_sim.py

# Any maintained benchmark (benchmarks/RESULTS.md lists them): `make bench-NAME` runs
# benchmarks/bench_NAME.py, or benchmarks/NAME.py where there is no bench_NAME.py, with ARGS.
bench-%: $(STAMP)
	$(PY) benchmarks/$(if $(wildcard benchmarks/bench_$*.py),bench_$*,$*).py $(ARGS)

# The docs' generated tables (risk sources, export formats), from the registries that own them.
docs: $(STAMP)
	$(PY) docs/tables.py

lint: $(STAMP)
	$(PY) -m pip install --quiet ruff
	$(PY) -m ruff check .

clean:
	rm -rf $(VENV) build dist *.egg-info
