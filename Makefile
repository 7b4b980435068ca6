# The README's two commands: `make demo` and `make test`. Each installs what it needs first.
PYTHON ?= python3
VENV ?= .venv
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: install demo test bench bench-scale

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	# torch==2.13.0 is pinned: pip takes this machine's local CPU build of exactly that version.
	$(VENV)/bin/pip install --quiet -e '.[test]'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

WEB_ASSETS := services/gateway/static/vendor/VERSIONS

# Leaflet and axe-core, pinned, from the npm registry; served by the gateway, never from a CDN.
$(WEB_ASSETS): scripts/install-web-assets.sh
	sh scripts/install-web-assets.sh

install: $(STAMP) $(WEB_ASSETS)

demo: install
	$(VENV)/bin/python -m services.launch

test: install
	bash scripts/install-browser.sh
	bash scripts/install-prometheus.sh
	bash scripts/install-docker.sh
	bash scripts/ensure-services.sh
	# The layering contracts and the lint rules hold before any test runs.
	$(VENV)/bin/lint-imports
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	# Everything is installed and up, so a database, browser, Prometheus or Docker test that cannot run fails instead of
	# skipping. --durations names the slowest tests in every run, so the suite's growth shows where it comes from.
	VPR_TEST_REQUIRE_DATABASES=1 VPR_TEST_REQUIRE_BROWSER=1 VPR_TEST_REQUIRE_PROMETHEUS=1 VPR_TEST_REQUIRE_DOCKER=1 $(VENV)/bin/pytest -q --durations=20

bench: install
	$(VENV)/bin/python bench/bench_gardens_point.py

# Every scale benchmark (issue 12) in turn, each under its time budget; COUNTRY=1 adds the 10^7 point.
bench-scale: install
	$(VENV)/bin/pip install --quiet -e '.[bench]'
	$(VENV)/bin/python bench/run_all.py $(if $(COUNTRY),--country)
