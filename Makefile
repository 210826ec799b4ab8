# Set-up and the two jobs the README opens with.  `make demo` and `make test`
# each install everything they need first: Debian packages (as root, or with
# sudo) and the Python packages into .venv.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
APT_PACKAGES := chromium libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6 postgresql nginx-light openssl
POSTGRES_URL := postgresql://popup:popup@127.0.0.1/postgres

.PHONY: demo test check check-py310 wheel-demo postgres system-packages install evaluate evaluation-docs bench clean

demo: install
	MUJOCO_GL=egl $(VENV)/bin/popup demo --out out/demo

test: install postgres
	MUJOCO_GL=egl POPUP_TEST_POSTGRES=$(POSTGRES_URL) $(PY) -m pytest -q -n 2 --dist loadfile

# Lint, types, the import layering and the fast tests: no apt, no PostgreSQL, well under 2 minutes
# (the fast tests on two workers, a test file per worker so that module fixtures are built once).
check: $(VENV)/.installed
	$(VENV)/bin/ruff check popup exporters tests bench
	$(VENV)/bin/mypy popup
	$(VENV)/bin/lint-imports --no-cache
	MUJOCO_GL=egl $(PY) -m pytest -q -m "not slow and not browser" -p no:cacheprovider -n 2 --dist loadfile

# The fast tests on the lowest Python that pyproject.toml promises (3.10), in a venv of their own.
# (pyenv's interpreter directly: its shim refuses a version that is not selected.)
PY310 ?= $(firstword $(wildcard /root/.pyenv/versions/3.10*/bin/python3.10 /usr/bin/python3.10))
check-py310:
	@test -n "$(PY310)" || { echo "SKIPPED: no Python 3.10 on this machine, the lowest supported Python is untested"; exit 0; }
	@test -z "$(PY310)" || $(MAKE) --no-print-directory .venv310/.installed
	@test -z "$(PY310)" || MUJOCO_GL=egl .venv310/bin/python -m pytest -q -m "not slow and not browser" -p no:cacheprovider -n 2 --dist loadfile

.venv310/.installed: pyproject.toml
	$(PY310) -m venv .venv310
	.venv310/bin/python -m pip install -q --upgrade pip
	.venv310/bin/python -m pip install -q -e ".[test]"
	touch $@

# `popup demo` from an installed wheel, in a fresh venv, outside the checkout.
wheel-demo: install
	rm -rf dist .venv-wheel && $(PY) -m pip wheel -q --no-deps -w dist .
	$(PYTHON) -m venv .venv-wheel && .venv-wheel/bin/python -m pip install -q --upgrade pip
	.venv-wheel/bin/python -m pip install -q "$$(ls dist/popup-*.whl)[all]"
	cd $$(mktemp -d) && MUJOCO_GL=egl $(CURDIR)/.venv-wheel/bin/popup demo --out demo && test -f demo/summary.json

# The local PostgreSQL cluster running, with a role for the web app's PostgreSQL tests.
postgres: system-packages
	@if [ "$$(id -u)" = 0 ]; then SUDO=; AS_PG="runuser -u postgres --"; else SUDO=sudo; AS_PG="sudo -u postgres"; fi; \
	cluster=$$(pg_lsclusters -h | awk 'NR==1 {print $$1, $$2}'); \
	$$SUDO pg_ctlcluster $$cluster start 2>/dev/null || true; \
	$$AS_PG psql -qtAc "SELECT 1 FROM pg_roles WHERE rolname = 'popup'" | grep -q 1 || \
	  $$AS_PG psql -qc "CREATE ROLE popup LOGIN SUPERUSER PASSWORD 'popup'"

# Debian packages: headless MuJoCo rendering (EGL, OSMesa) and Chromium for the web-app tests.
system-packages:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q $$missing; \
	fi

install: system-packages $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"
	touch $@

# The full KITTI study (needs the KITTI tracking training labels, calib and oxts).
KITTI ?= ../shared/data/kitti_tracking
evaluate: install
	$(VENV)/bin/popup evaluate --kitti $(KITTI) --out eval-report --force

# The committed study: docs/evaluation/ (results, figures) and docs/EVALUATION.md (the report).
# PARTICLES=10000 for a run of about an hour on two cores (default: the study's 50,000).
evaluation-docs: install
	$(VENV)/bin/popup evaluate --kitti $(KITTI) --out docs/evaluation --force $(if $(PARTICLES),--particles $(PARTICLES))
	sed 's#](\([a-z_]*\.png\))#](evaluation/\1)#' docs/evaluation/REPORT.md > docs/EVALUATION.md

bench: install
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf out eval-report .pytest_cache dist .venv310 .venv-wheel
