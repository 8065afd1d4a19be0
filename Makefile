# trackstiff: the two commands of the README's Quick start, and a few more.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test lint bench clean samples browser mutation

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)  ## set up, then the main job on the bundled samples into ./warehouse
	$(VENV)/bin/trackstiff demo

test: $(STAMP) browser  ## set up, then the test suite (no network)
	$(PY) -m pytest -q
	$(VENV)/bin/ruff check .

# The explorer's test opens its page in Debian's chromium (driven by Playwright, from the dev
# extra). Installed here when missing: as root (CI) with apt-get, else the user is told how.
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 \
	  || [ -n "$$TRACKSTIFF_CHROMIUM" ] || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian's chromium for the explorer's browser test"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium \
	      >/dev/null; \
	  else \
	    echo "the explorer's test needs chromium: sudo apt-get install chromium" \
	      "(or set TRACKSTIFF_CHROMIUM to a Chromium or Chrome binary)"; exit 1; \
	  fi; }

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)  ## every benchmark script; figures go to BENCHMARKS.md by hand
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

samples: $(STAMP)  ## regenerate data_samples/ with trackstiff synth
	$(PY) bench/make_samples.py

clean:
	rm -rf warehouse .pytest_cache .ruff_cache

# Mutation score of the core (docs/testing.md): slow (hours on 2 cores), so not in `make test`
# nor .ci/run. Config: [tool.mutmut] in pyproject.toml; results in ./mutants (git-ignored).
mutation: $(STAMP)
	nice -n 10 $(VENV)/bin/mutmut run --max-children 1
	$(VENV)/bin/mutmut results
