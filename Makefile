# spinereport: set-up, demo and tests. `make demo` and `make test` each run `make setup`
# first, so on a fresh Debian 12 machine they are the only commands needed.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
# What the product needs (off-screen rendering, WeasyPrint's PDF), and what only the
# tests add (PDF pages to images, a browser for the HTML report, TLS for the mail tests).
APT_RUN  := libosmesa6 libgl1 libglu1-mesa libpango-1.0-0 libpangoft2-1.0-0 \
            libharfbuzz0b libharfbuzz-subset0 fonts-dejavu-core
APT_TEST := poppler-utils chromium openssl
APT_PACKAGES ?= $(APT_RUN)
STAMP  := $(VENV)/.installed

.PHONY: setup system-packages test-packages demo test bench clean

setup: system-packages $(STAMP)

test-packages:
	@$(MAKE) --no-print-directory system-packages APT_PACKAGES="$(APT_RUN) $(APT_TEST)"

system-packages:
	@missing=""; for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if ! $(PYTHON) -c 'import ensurepip, venv' >/dev/null 2>&1; then missing="$$missing python3-venv"; fi; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" -ne 0 ] && SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi

$(STAMP): requirements.lock pyproject.toml
	@[ -x $(PY) ] || $(PYTHON) -m venv $(VENV) || { \
	  echo "python3 -m venv failed: installing python3-venv"; rm -rf $(VENV); \
	  SUDO=""; [ "$$(id -u)" -ne 0 ] && SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq python3-venv && \
	  $(PYTHON) -m venv $(VENV); }
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	$(PY) -m spinereport.warm
	@touch $(STAMP)

demo: setup
	PYOPENGL_PLATFORM=osmesa $(VENV)/bin/spinereport demo --cases cases --out out/demo

test: test-packages setup
	PYOPENGL_PLATFORM=osmesa $(PY) -m pytest -q -n 2 --durations=15 tests

# Accuracy and speed on the demo cases (made by `make demo`); see benchmarks/README.md.
bench: demo
	$(PY) benchmarks/accuracy.py cases/demo-eos cases/demo-conventional cases/demo-eos-scoliosis
	$(PY) benchmarks/fit_speed.py cases/demo-eos cases/demo-conventional cases/demo-eos-scoliosis

clean:
	rm -rf $(VENV) out
