# feedvib — every target does its own set-up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install postgres test demo bench lint clean

install: $(STAMP)

# torch first, pinned: 2.13.0 is a CPU build already on disk; anything else downloads CUDA.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# tests/test_tune_postgres.py starts a throw-away PostgreSQL server from Debian's binaries.
postgres:
	ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || command -v initdb >/dev/null || \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql)

# Two workers, one test file each at a time (module fixtures are built once): the suite
# takes about half the time on a 2-core machine. TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= 2

test: install postgres
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

demo: install
	$(PY) -m feedvib.demo $(if $(RIG),--rig $(RIG))

bench: install
	$(PY) -m benchmarks.run

lint: install
	$(VENV)/bin/ruff check feedvib tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
