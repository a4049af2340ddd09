# Two commands on a fresh machine: `make demo` and `make test` (both set up .venv first).
# Per-stage targets take Hydra overrides: make scenes ARGS="procedural.count=20"
PY := .venv/bin/python
STAMP := .venv/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)
ARGS ?=
# pytest processes (pytest-xdist; worksteal evens out the long end-to-end tests); the tests are
# independent (own temporary folders, free ports)
TEST_JOBS ?= 2

.PHONY: setup demo test test-all bench scenes trace gt shard train evaluate report run clean

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv .venv
	@# The local CPU build of torch first, so the project's torch>=2.4 adds nothing.
	$(PY) -m pip install -q --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install -q --disable-pip-version-check -e '.[dev]'
	@rm -f .venv/.installed-* && touch $@

setup: $(STAMP)

demo: setup
	$(PY) -m pipeline.run experiment=smoke $(ARGS)

test: setup
	$(PY) -m pytest -q -m "not slow" -n $(TEST_JOBS) --dist worksteal $(ARGS)

test-all: setup
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist worksteal $(ARGS)

scenes trace gt shard train evaluate report: setup
	$(PY) -m pipeline.$@ $(ARGS)

run: setup
	$(PY) -m pipeline.run $(ARGS)

# The CPU-sized runs recorded in docs/benchmarks.md (GPU commands are listed there too).
bench: setup
	$(PY) benchmarks/trace.py --device cpu --paths 200000
	$(PY) benchmarks/bvh.py --device cpu --rays 65536
	$(PY) benchmarks/density.py --device cpu --queries 4096 --photons 100000
	$(PY) benchmarks/gt.py --device cpu --paths 1e6 --per-pass 50000 --width 64 --height 64
	$(PY) benchmarks/shard.py --device cpu --photons 100000 --queries 2048 --rows 8192
	$(PY) benchmarks/train.py --device cpu --batch 128 --points 1024 --k 50 500
	$(PY) benchmarks/estimators.py --device cpu --size 48 --reference 4e6 --scene data/scenes/glass_ball.yaml data/scenes/rings.yaml data/scenes/water_pool.yaml

clean:
	rm -rf data/runs/smoke
