PY := .venv/bin/python
STAMP := .venv/.installed-stamp
SCENARIO ?= flat_rectangle

.PHONY: venv fly plan test bench lint format maps clean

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

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: $(STAMP)
	$(PY) -m ruff check --fix .
	$(PY) -m ruff format .

maps: $(STAMP)
	$(PY) maps/make_maps.py

clean:
	rm -rf .venv reports/*/ .pytest_cache
