PY := .venv/bin/python
STAMP := .venv/.installed-stamp
SCENARIO ?= flat_rectangle

.PHONY: venv fly plan test sysdeps bench mutate lint format maps clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# The main job: plan, fly the closed loop, write the report (prints its path).
fly: $(STAMP)
	$(PY) -m drake_gnc fly maps/$(SCENARIO)/mission.yaml --out reports/$(SCENARIO)

plan: $(STAMP)
	$(PY) -m drake_gnc plan maps/$(SCENARIO)/mission.yaml --out reports/$(SCENARIO)

# The system packages the tests need (the browser test's Chromium, the diagram's Graphviz):
# Debian's, installed when missing (as root, or through sudo).
SYSDEPS := chromium graphviz
APT := $(shell [ "$$(id -u)" = 0 ] || echo sudo) env DEBIAN_FRONTEND=noninteractive apt-get

sysdeps:
	@if ! command -v chromium >/dev/null || ! command -v dot >/dev/null; then \
	  $(APT) update -qq && $(APT) install -y -qq $(SYSDEPS) >/dev/null; fi

# A module's tests on one worker (their module fixtures fly once), the modules over the cores.
test: $(STAMP) sysdeps
	$(PY) -m pytest -q -n auto --dist loadfile

bench: $(STAMP)
	$(PY) bench/run_all.py

# Mutation testing of the modules that decide or report (docs/testing.md); MODULES=sim/verdict.py
# for one. Each module's survivors: build/mutate/<module>/survivors.txt.
MUTATE_STAMP := .venv/.mutate-stamp
$(MUTATE_STAMP): pyproject.toml $(STAMP)
	$(PY) -m pip install --quiet -e '.[test,mutate]'
	touch $(MUTATE_STAMP)

mutate: $(MUTATE_STAMP)
	$(PY) tests/mutate.py $(MODULES)

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: $(STAMP)
	$(PY) -m ruff check --fix .
	$(PY) -m ruff format .

maps: $(STAMP)
	$(PY) maps/make_maps.py

clean:
	rm -rf .venv reports/*/ .pytest_cache build/mutate
